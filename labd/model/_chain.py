"""The n-link rigid chain of Section 2.1 and Appendix A.

Frames and symbols (EQUATIONS.md section 1): the base stub of length ``l0`` lies along the
manipulator's straight axis ``y``; bending happens in the ``x``-``y`` plane. ``q[i]`` is the
rotation of link ``i`` relative to link ``i-1``; the absolute angle of link ``k`` is
``phi[k] = sum(q[:k+1])``; the tip rotation is ``theta = sum(q)``. Link ``k`` points along
``(sin phi_k, cos phi_k)``. A point mass ``m_k`` sits at the mid-point of each moving link;
rotational inertia of the links is neglected (as in Appendix A). An optional point mass at the
tip (a load the experiments attach, Section 4.2) adds its inertia and weight.

All quantities are SI as the paper gives them; arrays are ``float64``, shape ``(n,)`` or ``(n, n)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, TypeAlias

import numpy as np
import numpy.typing as npt

Vector: TypeAlias = npt.NDArray[np.float64]
Matrix: TypeAlias = npt.NDArray[np.float64]

#: The paper's n = 3 link fractions (Section 4): l0 = l3 = 0.125 lT, l1 = l2 = 0.375 lT.
PAPER_LINK_FRACTIONS_N3: tuple[float, ...] = (0.375, 0.375, 0.125)
PAPER_STUB_FRACTION_N3 = 0.125


def default_link_fractions(n: int) -> tuple[tuple[float, ...], float]:
    """Moving-link fractions of lT and the stub fraction for an n-joint chain.

    For n = 3 this is the paper's optimised split. For other n the paper gives no rule; labd
    puts the joints at the mid-points of n equal segments, which makes the stub and the tip
    link half a segment each (the n = 3 paper split has the same shape: 1/8, 3/8, 3/8, 1/8 is
    close to 1/6, 1/3, 1/3, 1/6). Returns ``(fractions_of_moving_links, stub_fraction)``.
    """
    if n < 1:
        raise ValueError(f"a chain needs at least one joint, got n = {n}")
    if n == 3:
        return PAPER_LINK_FRACTIONS_N3, PAPER_STUB_FRACTION_N3
    segment = 1.0 / n
    moving = tuple([segment] * (n - 1) + [segment / 2])
    return moving, segment / 2



class PlantDescription(Protocol):
    """What a chain is built from: a hardware profile's ``[plant]`` table, say."""

    @property
    def joints(self) -> int: ...
    @property
    def length_m(self) -> float: ...
    @property
    def mass_kg(self) -> float: ...
    @property
    def stiffness_n_m_per_rad(self) -> float: ...
    @property
    def damping_n_m_s_per_rad(self) -> float: ...

@dataclass(frozen=True)
class Chain:
    """Parameters of the rigid-link model: the "model as data" half of the pinocchio split.

    Attributes:
        lengths: moving link lengths ``l_1..l_n`` [m], shape (n,).
        masses: point masses ``m_1..m_n`` [kg] at the link mid-points, shape (n,).
        stiffness: joint stiffness ``k`` [N m/rad], identical for every joint (Assumption 2).
        damping: joint damping ``D0`` [N m s/rad], ``D = D0 I`` (Assumption 2).
        stub_length: fixed base stub ``l0`` [m] before joint 1 (its mass sits on the base).
        tip_mass: a point mass [kg] at the tip (end of link n), e.g. an attached load.
    """

    lengths: Vector
    masses: Vector
    stiffness: float
    damping: float
    stub_length: float = 0.0
    tip_mass: float = 0.0
    # Derived once: a[k, i] lever of link i for mass k, and c_ij = sum_k m_k a[k,i] a[k,j].
    lever: Matrix = field(init=False, repr=False, compare=False)
    coupling: Matrix = field(init=False, repr=False, compare=False)
    # T, lower-triangular ones: phi = T q. Matrix products beat flipped cumsums on 3x3.
    lower_ones: Matrix = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        lengths = np.asarray(self.lengths, dtype=np.float64).reshape(-1)
        masses = np.asarray(self.masses, dtype=np.float64).reshape(-1)
        if lengths.shape != masses.shape or lengths.size == 0:
            raise ValueError("lengths and masses must be non-empty and of equal length")
        if np.any(lengths <= 0) or np.any(masses <= 0):
            raise ValueError("link lengths and masses must be positive")
        if not (self.stiffness > 0 and np.isfinite(self.stiffness)):
            raise ValueError(f"stiffness must be positive, got {self.stiffness}")
        if not (self.damping >= 0 and np.isfinite(self.damping)):
            raise ValueError(f"damping must be non-negative, got {self.damping}")
        if not (self.tip_mass >= 0 and np.isfinite(self.tip_mass)):
            raise ValueError(f"tip mass must be non-negative, got {self.tip_mass}")
        n = lengths.size
        lever = np.tril(np.broadcast_to(lengths, (n, n)), k=-1) + np.diag(lengths / 2)
        # The tip mass's lever on joint i is the whole of link i: a[tip, i] = l_i.
        coupling = (np.einsum("k,ki,kj->ij", masses, lever, lever)
                    + self.tip_mass * np.outer(lengths, lengths))
        object.__setattr__(self, "lengths", lengths)
        object.__setattr__(self, "masses", masses)
        object.__setattr__(self, "lever", lever)
        object.__setattr__(self, "coupling", coupling)
        object.__setattr__(self, "lower_ones", np.tril(np.ones((n, n))))

    @property
    def n(self) -> int:
        """Number of joints (degrees of freedom)."""
        return int(self.lengths.size)

    @property
    def gravity_arm(self) -> Vector:
        """``sum_k m_k a[k, j]`` per link j, the tip mass included [kg m]: weight's lever."""
        result: Vector = self.masses @ self.lever + self.tip_mass * self.lengths
        return result

    @property
    def total_length(self) -> float:
        """``lT``: stub plus moving links [m]."""
        return float(self.stub_length + self.lengths.sum())

    @classmethod
    def of_plant(cls, plant: PlantDescription) -> Chain:
        """The chain a profile's ``[plant]`` describes (the paper's masses, :meth:`paper`)."""
        return cls.paper(plant.joints, length=plant.length_m, mass=plant.mass_kg,
                         stiffness=plant.stiffness_n_m_per_rad,
                         damping=plant.damping_n_m_s_per_rad)

    @classmethod
    def paper(
        cls,
        n: int = 3,
        *,
        length: float,
        mass: float,
        stiffness: float,
        damping: float,
        link_fractions: tuple[float, ...] | None = None,
        stub_fraction: float | None = None,
    ) -> Chain:
        """Build the chain the paper's way: masses proportional to link lengths.

        ``link_fractions`` (of ``length``, one per moving link) override the default split;
        with them, the stub takes whatever is left of 1 unless ``stub_fraction`` is given.
        """
        fractions, stub = default_link_fractions(n)
        if link_fractions is not None:
            if len(link_fractions) != n:
                raise ValueError(f"link_fractions needs {n} entries, got {len(link_fractions)}")
            fractions = tuple(float(f) for f in link_fractions)
            stub = 1.0 - sum(fractions) if stub_fraction is None else stub_fraction
        elif stub_fraction is not None:
            stub = stub_fraction
        if stub < -1e-12 or any(f <= 0 for f in fractions):
            raise ValueError("link fractions must be positive and sum to at most 1")
        lengths = length * np.asarray(fractions)
        return cls(
            lengths=lengths,
            masses=mass * lengths / length,
            stiffness=stiffness,
            damping=damping,
            stub_length=max(stub, 0.0) * length,
        )

    def with_parameters(
        self, *, stiffness: float | None = None, damping: float | None = None
    ) -> Chain:
        """A copy with another stiffness or damping (plant/controller mismatch)."""
        return Chain(
            lengths=self.lengths,
            masses=self.masses,
            stiffness=self.stiffness if stiffness is None else stiffness,
            damping=self.damping if damping is None else damping,
            stub_length=self.stub_length,
            tip_mass=self.tip_mass,
        )

    def with_tip_mass(self, tip_mass: float) -> Chain:
        """A copy carrying a point mass [kg] at the tip (0: none)."""
        return Chain(lengths=self.lengths, masses=self.masses, stiffness=self.stiffness,
                     damping=self.damping, stub_length=self.stub_length, tip_mass=tip_mass)


def absolute_angles(q: Vector) -> Vector:
    """``phi = T q``: absolute angle of each link from the straight axis [rad]."""
    return np.cumsum(q)


def mass_matrix(chain: Chain, q: Vector) -> Matrix:
    """``M(q) = T^T [c_ij cos(phi_i - phi_j)] T`` (EQUATIONS.md section 1; (A1) for n = 3).

    Shape (n, n), symmetric positive definite.
    """
    T = chain.lower_ones
    phi = T @ q
    m_phi = chain.coupling * np.cos(phi[:, None] - phi[None, :])
    result: Matrix = T.T @ m_phi @ T
    return result


def velocity_quadratic(chain: Chain, q: Vector, qdot: Vector) -> Vector:
    """``1/2 qdot^T (dM/dq_k) qdot`` for every k, shape (n,).

    With ``w = T qdot`` (absolute angular rates) and ``S_lj = c_lj sin(phi_l - phi_j)``,
    ``w^T (dM_phi/dphi_l) w = -2 w_l (S w)_l`` and ``dphi_l/dq_k = 1`` for ``l >= k``,
    so the result is ``-T^T (w * (S w))``.
    """
    T = chain.lower_ones
    phi = T @ q
    w = T @ qdot
    s = chain.coupling * np.sin(phi[:, None] - phi[None, :])
    result: Vector = -(T.T @ (w * (s @ w)))
    return result


def potential_energy(chain: Chain, q: Vector) -> float:
    """``V(q) = k/2 sum q_i^2`` (Assumption 2; gravity is a disturbance, not part of V)."""
    return 0.5 * chain.stiffness * float(q @ q)


def hamiltonian(chain: Chain, q: Vector, p: Vector) -> float:
    """``H = 1/2 p^T M^-1 p + V(q)`` [J]."""
    return 0.5 * float(p @ np.linalg.solve(mass_matrix(chain, q), p)) + potential_energy(chain, q)


def hamiltonian_gradient_q(chain: Chain, q: Vector, p: Vector) -> Vector:
    """``dH/dq`` at fixed p: ``-1/2 qdot^T (dM/dq) qdot + k q`` with ``qdot = M^-1 p``."""
    qdot: Vector = np.linalg.solve(mass_matrix(chain, q), p).astype(np.float64)
    return -velocity_quadratic(chain, q, qdot) + chain.stiffness * q


def mass_positions(chain: Chain, q: Vector) -> Matrix:
    """Positions (x, y) of the n point masses [m], shape (n, 2)."""
    phi = absolute_angles(q)
    x = chain.lever @ np.sin(phi)
    y = chain.lever @ np.cos(phi) + chain.stub_length
    return np.stack([x, y], axis=1)


def joint_positions(chain: Chain, q: Vector) -> Matrix:
    """Polyline of the chain: base, joints 1..n and the tip, shape (n + 2, 2) [m]."""
    phi = absolute_angles(q)
    steps = chain.lengths[:, None] * np.stack([np.sin(phi), np.cos(phi)], axis=1)
    points = np.vstack([[0.0, 0.0], [0.0, chain.stub_length], steps])
    return np.cumsum(points, axis=0)


@dataclass(frozen=True)
class TipPose:
    """Tip of the chain in the bending plane: position [m] and rotation ``theta`` [rad]."""

    x: float
    y: float
    theta: float


def tip_pose(chain: Chain, q: Vector) -> TipPose:
    """Forward kinematics of the tip."""
    end = joint_positions(chain, q)[-1]
    return TipPose(x=float(end[0]), y=float(end[1]), theta=float(np.sum(q)))
