from pathlib import Path
OUT = Path("scenarios/paper")
PLANT = """[plant]        # the paper's "ideal manipulator" (Section 4.1), SI units
n = 3
stiffness = 5.0
length = 0.1
mass = 1.5
damping = 0.01
"""
def dist(kind, value, mounting=None):
    s = f'[disturbance]\nkind = "{kind}"\nvalue = {value}\nonset_s = 0.0\n'
    if mounting: s += f'mounting = "{mounting}"\n'
    return s
def es(alpha, estimator, kv=4.0, kp=0.01, km=20.0):
    return f'[controller]\nkind = "energy_shaping"\nkv = {kv}\nkp = {kp}\nkm = {km}\nalpha = {alpha}\nestimator = "{estimator}"\nu_min = -inf  # the paper\'s simulations leave u unbounded\n'
def compact(alpha, n, kv=4.0, kp=0.01, km=20.0):
    return f'[controller]\nkind = "compact"\nkv = {kv}\nkp = {kp}\nkm = {km}\nalpha = {alpha}\nn = {n}\nu_min = -inf\n'
def pid(Ki, Kp=0.2, Kv=0.2):
    return f'[controller]\nkind = "pid"\nKp = {Kp}\nKv = {Kv}\nKi = {Ki}\nu_min = -inf  # the paper\'s PID input goes below zero in Fig. 2\n'
def claim(quantity, says, **kw):
    s = f'\n[[paper]]\nquantity = "{quantity}"\nsays = "{says}"\n'
    for k, v in kw.items():
        s += f'{k} = "{v}"\n' if isinstance(v, str) else f"{k} = {v}\n"
    return s
def write(name, figure, title, dist_s, ctrl_s, claims):
    text = f'title = "{title}"\nfigure = "{figure}"\nduration_s = 10.0\n\n{PLANT}\n{dist_s}\n{ctrl_s}\n[setpoint]\ntheta = 1.5707963267948966  # pi/2, q_d = pi/6\n' + "".join(claims)
    (OUT / f"{name}.toml").write_text(text)
NO_OS = lambda: claim("overshoot_pct", "no overshoot", value=0.0, tolerance=0.5)
REACH = lambda: claim("final_error_pct", "reaches theta_d", at_most=0.5)
for a in (10, 20):
    extra = []
    if a == 20:
        extra = [claim("max_cc_deviation_rad", "leaves CC in the transient (Fig. 5a)", at_least=0.01),
                 claim("final_cc_deviation_rad", "CC at equilibrium (Fig. 5a)", at_most=0.001)]
    write(f"fig2a_es_alpha{a}", "Fig. 2a" + (", 5a" if a == 20 else ""), f"tip moment d = -1, law (10)+(26), alpha = {a}",
          dist("tip_moment", -1.0), es(a, "unstructured"),
          [NO_OS(), REACH(), claim("estimate_final", "d0~ -> -1", value=-1.0, relative_tolerance=0.02)] + extra)
    write(f"fig3a_es_alpha{a}", "Fig. 3a" + (", 5b" if a == 20 else ""), f"tip force P = -10, law (10)+(26), alpha = {a}",
          dist("tip_force", -10.0), es(a, "unstructured"),
          [NO_OS(), REACH(), claim("estimate_final", "d0~ -> -10", value=-10.0, relative_tolerance=0.02)]
          + ([claim("final_cc_deviation_rad", "equilibrium not CC (Fig. 5b)", at_least=0.01),
              claim("equilibrium_21_error_rad", "equilibrium satisfies (21)", at_most=0.001)] if a == 20 else []))
for Ki, m, f in ((10, 8.7, 11.0), (20, 22.5, 25.4)):
    write(f"fig2b_pid_ki{Ki}", "Fig. 2b", f"tip moment d = -1, PID, Ki = {Ki}", dist("tip_moment", -1.0), pid(Ki),
          [claim("overshoot_pct", f"{m} %", value=m, tolerance=0.5), REACH()])
    write(f"fig3b_pid_ki{Ki}", "Fig. 3b", f"tip force P = -10, PID, Ki = {Ki}", dist("tip_force", -10.0), pid(Ki),
          [claim("overshoot_pct", f"{f} %", value=f, tolerance=0.5), REACH()])
write("sec41_es_alpha0", "Sec. 4.1", "tip moment d = -1, law (10)+(26), alpha = 0", dist("tip_moment", -1.0), es(0.0, "unstructured"),
      [claim("final_error_pct", "large steady-state error", at_least=5.0)])
write("sec41_pid_ki0", "Sec. 4.1", "tip moment d = -1, PID, Ki = 0", dist("tip_moment", -1.0), pid(0.0),
      [claim("final_error_pct", "large steady-state error", at_least=5.0)])
for mount in ("up", "down"):
    other = "down" if mount == "up" else "up"
    write(f"fig4a_es_gravity_{mount}", "Fig. 4a", f"weight x10, mounting {mount}, law (10)+(26), alpha = 20",
          dist("gravity", 98.1, mount), es(20, "unstructured"),
          [REACH(), claim("overshoot_pct", "smooth, similar for both mountings", at_most=2.0)])
    write(f"fig4b_pid_gravity_{mount}", "Fig. 4b", f"weight x10, mounting {mount}, PID, Ki = 2",
          dist("gravity", 98.1, mount), pid(2.0), [REACH()])
for n in (3, 6, 30):
    claims = [REACH(), claim("overshoot_pct", "limited differences, no extra overshoot", at_most=2.0)]
    if n == 3:
        claims.append(claim("max_theta_difference_rad", "very close to (10)+(26) when n matches",
                            at_most=0.02, reference="fig2a_es_alpha20"))
    write(f"fig6a_compact_n{n}", "Fig. 6a", f"tip moment d = -1, law (29), n = {n}, alpha = 20",
          dist("tip_moment", -1.0), compact(20, n), claims)
    claims = [REACH(), claim("overshoot_pct", "limited differences, no extra overshoot", at_most=2.0)]
    if n == 3:
        claims.append(claim("max_theta_difference_rad", "very close to (10)+(26) when n matches",
                            at_most=0.02, reference="fig3a_es_alpha20"))
    write(f"fig6b_compact_n{n}", "Fig. 6b", f"tip force P = -10, law (29), n = {n}, alpha = 20",
          dist("tip_force", -10.0), compact(20, n), claims)
write("figC1a_es_alpha20", "Fig. C1a", "tip moment d = -1, law (10)+(26), kv = 0.5, kp = 1, km = 2, alpha = 20",
      dist("tip_moment", -1.0), es(20, "unstructured", kv=0.5, kp=1.0, km=2.0),
      [REACH(), claim("settling_time_s", "faster than Fig. 2a", at_most=2.0),
       claim("estimate_final", "d0~ -> -1", value=-1.0, relative_tolerance=0.02)])
write("figC1b_pid_ki20", "Fig. C1b", "tip moment d = -1, PID Kp = 2, Kv = 0.25, Ki = 20",
      dist("tip_moment", -1.0), pid(20.0, Kp=2.0, Kv=0.25),
      [REACH(), claim("overshoot_pct", "noticeable overshoot", at_least=3.0)])
