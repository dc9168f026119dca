"""Why seed 000's Table 1 gains bounce on the simulated FR3 (issue #18): one insertion per
controller on the same draw, the contact measured from the first touch, and the contact loop's
poles from the arm's stiffness at the tip.

Controllers (``--controllers``):
* ``ours``   — the default ``SkillConfig``;
* ``table1`` — ours with Table 1's M_p, D_p, K_p in every phase (and the press at the seed's
  5 mm under the surface: 0.75 N at K_z = 150 N/m), everything else ours (spiral, direct approach);
* ``table1-damped`` — ``table1`` with D_z = 250 N·s/m (what the contact loop says ζ = 0.3 needs);
* ``seed``   — the seed as published (``peghole.control.seed_profile``: Table 1, eq. 19's Lissajous,
  the approach through the admittance).

Per controller: contact losses (true force < 0.05 N for ≥ 5 ms after > 0.5 N) and the share of
time out of contact in the first ``--window`` s after the first touch (or until the search ends),
the estimated force's std / peak-to-peak / dominant frequency, the tip's lift, the peak true
force, the outcome; and the contact loop's least damped pole (``control.contact_loop``) from
k_tip = the FR3's joint stiffness seen at the tip along the axis, at the first touch. Writes
``bounce.png`` (force along the axis and tip height against time since the first touch) and
``bounce.json`` under ``--out``.

    PYTHONPATH=. .venv/bin/python benchmarks/table1_bounce.py --out runs/table1_bounce
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from peghole.campaign.execute import provenance  # noqa: E402
from peghole.control.contact_loop import bounce_metrics, damping_for, dominant_pole, tip_stiffness  # noqa: E402
from peghole.control.seed_profile import SEED_PRESS_DEPTH_M, controller_config, table1_gains  # noqa: E402
from peghole.control.skill import PHASES, SkillConfig  # noqa: E402


CONTROLLERS = ["ours", "table1", "table1-damped", "seed"]
TABLE1_DAMPED_D_Z = 250.0  # N·s/m: above the 217 the contact loop asks for ζ = 0.3 at k_tip ≈ 7.9 kN/m


def skill_for(name: str) -> SkillConfig:
    """The skill settings of one compared controller (module doc)."""
    if name in ("table1", "table1-damped"):
        b = SkillConfig()
        g = table1_gains()
        if name == "table1-damped":  # the contact loop's prediction put to the test: D_z for ζ ≈ 0.3
            g = g.model_copy(update={"D_p": (*g.D_p[:2], TABLE1_DAMPED_D_Z, *g.D_p[3:])})
        return b.model_copy(update={"admittance": g, "admittance_search": None,
                                    "search": b.search.model_copy(update={"press_force_N": SEED_PRESS_DEPTH_M * g.K_p[2]})})
    return controller_config(name)


def run_controller(name: str, args) -> dict:
    """One insertion with controller ``name`` on the fixed draw; its traces and metrics."""
    from peghole.cell.insert_job import InsertJob, run_insert
    from peghole.robots import FR3Model
    from peghole.sim.workcell import WorkcellConfig

    skill = skill_for(name)
    if args.keep_searching:  # no abort on a lost contact (the seed describes none): the search's timeout only
        skill = skill.model_copy(update={"search": skill.search.model_copy(
            update={"lost_contact_s": skill.search.timeout_s + 1.0})})
    wc = WorkcellConfig().model_copy(update={"clearance_m": args.clearance_mm * 1e-3})
    job = InsertJob(workpiece="panel", hole=args.hole, position_error_m=args.position_error_mm * 1e-3,
                    axis_error_deg=args.axis_error_deg, seed=args.seed, start="above", record=True, skill=skill,
                    workcell=wc)
    t0 = time.perf_counter()
    r = run_insert(job)
    wall = time.perf_counter() - t0
    tr = r.traces
    t, phase = np.asarray(tr["t"]), np.asarray(tr["phase"])
    f_true = np.asarray(tr["f_true"], float)
    f_est_n = np.asarray(tr["f_est_n"], float)
    height = np.asarray(tr["tip_hole"], float)[:, 2]  # along the true hole axis, out of the material
    # the search's end: the first period of engage/insert/release/retract after contact
    after = np.isin(phase, [PHASES.index(p) for p in ("engage", "insert", "release", "retract")])
    t_end = float(t[np.flatnonzero(after)[0]]) if after.any() else float(t[-1])
    m = bounce_metrics(t, f_true, f_est_n, height, t_end, window_s=args.window)
    # the contact loop along z_e: eq. 13's z gains of the search, k_tip at the first touch
    g = skill.admittance_search or skill.admittance
    k_tip = float("nan")
    if np.isfinite(m["t_contact_s"]):
        i = int(np.searchsorted(t, m["t_contact_s"]))
        model = FR3Model(T_flange_tool=wc.grasp.nominal_T_flange_tip())
        J = model.jacobian(np.asarray(tr["q"])[i], "tool")
        k_tip = tip_stiffness(J, np.asarray(wc.joint_stiffness), -np.asarray(tr["estimate_axis"]))
    pole = dominant_pole(g.M_p[2], g.D_p[2], g.K_p[2], k_tip if np.isfinite(k_tip) else 3.5e4,
                         Lambda=skill.clik.Lambda[2], observer_gain_per_s=skill.observer_gain_per_s)
    return {"controller": name, "success": bool(r.success), "failure_reason": r.failure_reason,
            "search_s": float(r.search_s), "peak_true_force_n": float(r.peak_true_force_n), **m,
            "k_tip_N_m": k_tip, "gains_z": {"M": g.M_p[2], "D": g.D_p[2], "K": g.K_p[2]},
            "pole_hz": pole.frequency_hz, "pole_damping_ratio": pole.damping_ratio, "pole_abs_z": pole.magnitude,
            "t_end_s": t_end, "wall_s": wall, "trace": {"t": t, "f_true": f_true, "f_est_n": f_est_n, "height": height}}


def plot(rows: list[dict], path: Path, window: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_f, ax_h) = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    for r, c in zip(rows, ("tab:green", "tab:orange", "tab:red", "tab:blue")):
        tr = r["trace"]
        t0 = r["t_contact_s"] if np.isfinite(r["t_contact_s"]) else 0.0
        sel = (tr["t"] >= t0 - 0.2) & (tr["t"] <= min(t0 + window, r["t_end_s"]))  # until the search ends
        tt = tr["t"][sel] - t0
        ax_f.plot(tt, tr["f_est_n"][sel], color=c, lw=1.0, label=f"{r['controller']}: estimated along n̂")
        ax_f.plot(tt, tr["f_true"][sel], color=c, lw=0.7, ls=":", label=f"{r['controller']}: true |f|")
        ax_h.plot(tt, tr["height"][sel] * 1e3, color=c, lw=1.0,
                  label=f"{r['controller']}: {r['contact_losses']} contact losses, ζ = {r['pole_damping_ratio']:.3f}")
    ax_f.set_ylabel("force (N)")
    ax_f.legend(fontsize=7, ncol=2)
    ax_f.set_title("after the first touch: force along the hole axis, tip height (simulated FR3, nominal world)")
    ax_h.set_ylabel("tip height above the entry face (mm)")
    ax_h.set_xlabel("time since the first touch (s)")
    ax_h.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)




def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controllers", nargs="+", default=["ours", "table1", "seed"], choices=CONTROLLERS)
    ap.add_argument("--hole", default="h1")
    ap.add_argument("--position-error-mm", type=float, default=3.0)
    ap.add_argument("--axis-error-deg", type=float, default=1.0)
    ap.add_argument("--clearance-mm", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--window", type=float, default=2.0, help="seconds after the first touch that are measured")
    ap.add_argument("--keep-searching", action="store_true", help="no abort on a lost contact (only the search "
                    "timeout ends it): what the bounce does over a whole search")
    ap.add_argument("--out", type=Path, default=Path("runs/table1_bounce"))
    args = ap.parse_args()
    meta = provenance(ROOT)
    t0 = time.perf_counter()
    rows = [run_controller(c, args) for c in args.controllers]
    wall = time.perf_counter() - t0
    print(f"\npanel {args.hole}, estimate off {args.position_error_mm} mm / {args.axis_error_deg}°, clearance "
          f"{args.clearance_mm} mm, seed {args.seed}; the first {args.window} s after the first touch "
          "(simulated FR3, nominal world)")
    print(f"{'controller':>10} {'inserted':>8} {'search':>7} {'losses':>6} {'/s':>5} {'out':>5} {'f̂ std':>6} "
          f"{'f̂ p2p':>6} {'f̂ Hz':>5} {'lift':>6} {'peak f':>7} {'k_tip':>7} {'M/D/K z':>14} {'pole':>7} {'ζ':>7}")
    for r in rows:
        g = r["gains_z"]
        print(f"{r['controller']:>10} {str(r['success']):>8} {r['search_s']:>6.2f}s {r['contact_losses']:>6d} "
              f"{r['losses_per_s']:>5.1f} {100 * r['out_of_contact_share']:>4.0f}% {r['f_est_std_N']:>5.2f}N "
              f"{r['f_est_p2p_N']:>5.1f}N {r['f_est_peak_hz']:>5.1f} {r['lift_mm']:>4.2f}mm {r['peak_true_N']:>6.1f}N "
              f"{r['k_tip_N_m'] / 1e3:>5.1f}kN {g['M']:>3g}/{g['D']:>3g}/{g['K']:>4g} {r['pole_hz']:>5.1f}Hz "
              f"{r['pole_damping_ratio']:>7.3f}")
        if not r["success"]:
            print(f"{'':>12}failed: {r['failure_reason']}")
    # the mechanism in numbers: eq. 13 alone (free air) and the contact loop at the measured k_tip
    print("\nalong z_e: eq. 13 alone (free air) and in the contact loop (k_tip, Λ_z, K_O; control.contact_loop)")
    for r in rows:
        g, k = r["gains_z"], r["k_tip_N_m"]
        wn, zf = np.sqrt(g["K"] / g["M"]), g["D"] / (2 * np.sqrt(g["K"] * g["M"]))
        need = damping_for(g["M"], g["K"], k) if np.isfinite(k) else float("nan")
        r["free_air"] = {"wn_rad_s": float(wn), "zeta": float(zf)}
        r["D_for_zeta_0_3"] = need
        print(f"{r['controller']:>10}: free air ω_n {wn:5.1f} rad/s ζ {zf:.2f}; in contact {r['pole_hz']:.1f} Hz "
              f"ζ {r['pole_damping_ratio']:.3f} (|z| {r['pole_abs_z']:.4f}); ζ = 0.3 needs D_z ≥ {need:.0f} N·s/m "
              f"at M_z {g['M']:g} kg")
    args.out.mkdir(parents=True, exist_ok=True)
    plot(rows, args.out / "bounce.png", args.window)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {"machine": meta | {"loadavg_end": os.getloadavg()}, "wall_s": wall, "peak_rss_mb": peak_mb,
           "args": {k: str(v) for k, v in vars(args).items()},
           "rows": [{k: v for k, v in r.items() if k != "trace"} for r in rows]}
    (args.out / "bounce.json").write_text(json.dumps(out, indent=1, default=float))
    print(f"\nwrote {args.out / 'bounce.png'} and bounce.json; {wall:.0f} s, peak memory {peak_mb:.0f} MB")


if __name__ == "__main__":
    import cpu_clock  # CPU time beside wall time, printed at exit

    cpu_clock.report_at_exit()
    main()
