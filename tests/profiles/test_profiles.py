"""Hardware profiles: every shipped one loads; malformed ones fail naming file and key."""

from __future__ import annotations

from pathlib import Path

import pytest

from labd.core import ProfileError
from labd.profiles import REPOSITORY_PROFILES_DIR, available_profiles, load_profile

SHIPPED = available_profiles([REPOSITORY_PROFILES_DIR])


def test_the_three_profiles_of_the_design_are_shipped() -> None:
    assert {"sim", "emulated", "garriga2018"} <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_profile_loads(name: str) -> None:
    profile = load_profile(REPOSITORY_PROFILES_DIR / f"{name}.toml")
    assert profile.name == name
    assert profile.source.endswith(f"{name}.toml")
    assert load_profile(name, [REPOSITORY_PROFILES_DIR]) == profile


def test_sim_simulates_the_papers_prototype_at_the_trackers_rate() -> None:
    profile = load_profile("sim", [REPOSITORY_PROFILES_DIR])
    bench = load_profile("garriga2018", [REPOSITORY_PROFILES_DIR])
    assert profile.tier == "sim" and profile.plant == bench.plant
    assert profile.loop.rate_hz == 40.0
    assert profile.emulator is not None and profile.emulator.regulator_lag_s > 0


def test_garriga2018_is_the_papers_prototype_in_si() -> None:
    profile = load_profile("garriga2018", [REPOSITORY_PROFILES_DIR])
    plant = profile.plant
    assert profile.tier == "bench"
    assert plant.length_m == pytest.approx(30e-3)  # 30 mm
    assert plant.mass_kg == pytest.approx(1.5e-3)  # 1.5 g
    assert plant.stiffness_n_m_per_rad == pytest.approx(4.0e-3)  # k = 4 N mm/rad
    assert plant.damping_n_m_s_per_rad == pytest.approx(0.03e-3)  # D0 = 0.03 N mm s/rad
    assert profile.actuation.max_pressure_bar == (2.5, 2.5, 2.5)
    assert profile.board is not None and profile.board.url and profile.board.watchdog_timeout_s
    assert profile.tracker is not None and profile.tracker.url
    assert profile.regulators is not None and len(profile.regulators.channels) == 3


def test_emulated_mirrors_the_bench() -> None:
    emulated = load_profile("emulated", [REPOSITORY_PROFILES_DIR])
    bench = load_profile("garriga2018", [REPOSITORY_PROFILES_DIR])
    assert emulated.plant == bench.plant and emulated.actuation == bench.actuation
    assert emulated.emulator is not None and emulated.board is not None
    assert emulated.board.url is None  # assigned by the emulator at run time
    assert emulated.emulator.tracker_noise_mm_rms == 0.7
    assert emulated.emulator.tracker_noise_deg_rms == 0.2


GOOD = REPOSITORY_PROFILES_DIR.joinpath("garriga2018.toml").read_text(encoding="utf-8")


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("watchdog_timeout_s = 0.2", "watchdog_timeout = 0.2", "board.watchdog_timeout"),
        ('rate_hz = 40.0', 'rate_hz = "40"', "loop.rate_hz"),
        ("joints = 3", "joints = true", "plant.joints"),
        ("stiffness_n_m_per_rad = 0.004", "stiffness_n_m_per_rad = -0.004",
         "plant.stiffness_n_m_per_rad"),
        ("mass_kg = 0.0015\n", "", "plant.mass_kg"),
        ('tier = "bench"', 'tier = "bench-top"', "tier"),
        ("max_pressure_bar = [2.5, 2.5, 2.5]", "max_pressure_bar = [2.5, 2.5]",
         "actuation.max_pressure_bar"),
        ("heartbeat_period_s = 0.05", "heartbeat_period_s = 0.15", "board.heartbeat_period_s"),
        ("rate_hz = 40.0", "rate_hz = 8.0", "board.watchdog_timeout_s"),  # < 2 periods
        ('url = "/dev/ttyACM0"', "", "board.url"),
        ("{ offset_v = 0.10, gain_bar_per_v = 1.0 },\n]",
         "{ offset_v = 0.10, gain_bar_per_v = 0.5 },\n]", "regulators.channels.2"),
        ("[plant]", "[plant]\nunits = \"mm\"", "plant.units"),
        ("# [[tracker.tool_definitions]]\n# port = 1\n# rom = \"roms/sensor.rom\"",
         "[[tracker.tool_definitions]]\nport = 1\nrom = \"a.rom\"\n"
         "[[tracker.tool_definitions]]\nport = 1\nrom = \"b.rom\"",
         "tracker.tool_definitions.1.port"),
        ("# hardware_handshake = true", "hardware_handshake = 1", "tracker.hardware_handshake"),
    ],
)  # fmt: skip
def test_malformed_profiles_fail_naming_file_and_key(
    tmp_path: Path, old: str, new: str, key: str
) -> None:
    assert old in GOOD
    path = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(ProfileError) as failure:
        load_profile(path)
    assert failure.value.source == str(path)
    assert failure.value.key == key
    assert str(path) in str(failure.value) and key in str(failure.value)


def test_tool_definitions_and_handshake_are_read_from_the_tracker_table(tmp_path: Path) -> None:
    text = GOOD.replace("# hardware_handshake = true", "hardware_handshake = true").replace(
        '# [[tracker.tool_definitions]]\n# port = 1\n# rom = "roms/sensor.rom"',
        '[[tracker.tool_definitions]]\nport = 2\nrom = "roms/sensor.rom"')
    tracker = load_profile(write(tmp_path, text)).tracker
    assert tracker is not None and tracker.hardware_handshake
    assert [(d.port, d.rom) for d in tracker.tool_definitions] == [(2, "roms/sensor.rom")]


def test_a_miswiring_of_the_emulated_bench_must_be_a_permutation(tmp_path: Path) -> None:
    text = REPOSITORY_PROFILES_DIR.joinpath("emulated.toml").read_text(encoding="utf-8")
    miswired = "[emulator]\nchamber_of_output = [0, 0, 2]\n"
    path = write(tmp_path, text.replace("[emulator]\n", miswired))
    with pytest.raises(ProfileError) as failure:
        load_profile(path)
    assert failure.value.key == "emulator.chamber_of_output"


def test_non_finite_numbers_are_refused(tmp_path: Path) -> None:
    path = write(tmp_path, GOOD.replace("moment_per_bar_n_m = 1.2e-3", "moment_per_bar_n_m = nan"))
    with pytest.raises(ProfileError) as failure:
        load_profile(path)
    assert failure.value.key == "actuation.moment_per_bar_n_m"


def test_invalid_toml_names_the_file(tmp_path: Path) -> None:
    path = write(tmp_path, "tier = \n")
    with pytest.raises(ProfileError, match="not valid TOML") as failure:
        load_profile(path)
    assert failure.value.source == str(path)


def test_unknown_name_lists_the_known_profiles() -> None:
    with pytest.raises(ProfileError, match=r"known: .*garriga2018"):
        load_profile("no-such-rig", [REPOSITORY_PROFILES_DIR])


def test_profiles_env_folder_comes_first(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "sim.toml").write_text(GOOD, encoding="utf-8")
    monkeypatch.setenv("LABD_PROFILES_DIR", str(tmp_path))
    assert load_profile("sim").tier == "bench"
