"""Evaluate the shared reference estimates (rpg VIO mono/stereo, OpenVINS, Kimera) against the
EuRoC ground truth with every alignment; writes docs/reference_estimates.md and, for the
position+yaw alignment, one compare report per sequence under docs/reference_estimates/.

    python benchmarks/reference_report.py
"""

from __future__ import annotations

from pathlib import Path

from vigraph.eval import evaluate, load_estimate, load_gt
from vigraph.eval.report import write_report

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
SEQS = {"MH_01": "MH_01_easy", "MH_03": "MH_03_medium", "MH_05": "MH_05_difficult",
        "V2_01": "V2_01_easy", "V2_02": "V2_02_medium", "V2_03": "V2_03_difficult"}


def estimates():
    ref = SHARED / "reference_estimates" / "euroc"
    for short, seq in SEQS.items():
        for kind in ("mono", "stereo"):
            yield seq, f"rpg vio_{kind}", ref / f"rpg_laptop_vio_{kind}_{short}" / "stamped_traj_estimate.txt"
    yield "V1_01_easy", "OpenVINS", ref / "openvins_V1_01_easy.txt"
    yield "V1_01_easy", "Kimera-VIO", ref / "kimera_V1_01_easy.csv"


def main():
    lines = ["# Reference estimates against EuRoC ground truth", "",
             "`python benchmarks/reference_report.py`. Estimates shipped with rpg_trajectory_evaluation "
             "(laptop VIO mono/stereo), an OpenVINS and a Kimera-VIO run on V1_01; ground truth "
             "`euroc/groundtruth/<seq>.txt` (V1_01: the OpenVINS re-computed one). ATE RMSE [m] "
             "(and % of the distance travelled) for every alignment on all poses; RPE mean "
             "translation error [%] over 10-50% of the path length (rpg's lengths).", "",
             "| sequence | estimate | poses | path [m] | ATE se3 | ATE sim3 | ATE posyaw | ATE none | "
             "ATE posyaw first frame | sim3 scale err [%] | RPE [%] (posyaw) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    per_seq = {}
    for seq, name, path in estimates():
        gt = load_gt(SHARED / "euroc" / "groundtruth" / f"{seq}.txt")
        est = load_estimate(path)
        cells = {}
        for method in ("se3", "sim3", "posyaw", "none"):
            ev = evaluate(est, gt, method, name=name)
            cells[method] = ev
        first = evaluate(est, gt, "posyaw", n_first=1, name=name)
        pe = cells["posyaw"].metrics
        def ate(ev):
            m = ev.metrics
            return f"{m['ate']['translation']['rmse']:.3f} ({m['ate_pct_of_distance']:.2f}%)"
        rpe = sum(r["translation_pct"]["mean"] for r in pe["rpe"]) / len(pe["rpe"])
        lines.append(f"| {seq} | {name} | {pe['poses_matched']} | {pe['path_length_m']:.1f} | "
                     + " | ".join(ate(cells[m]) for m in ("se3", "sim3", "posyaw", "none"))
                     + f" | {ate(first)} | {pe['scale_error_pct']:.2f} | {rpe:.2f} |")
        per_seq.setdefault(seq, []).append(cells["posyaw"])
    out = ROOT / "docs" / "reference_estimates"
    for seq, evs in per_seq.items():
        _, html = write_report(evs, out / seq, title=f"Reference estimates on {seq} (posyaw)",
                               gt_name=f"euroc/groundtruth/{seq}.txt")
        html.unlink()  # the repository keeps the Markdown and PNGs (the HTML embeds them again)
        lines.append("")
    lines = [ln for ln in lines if ln != ""] + [""] + [
        "Per-sequence reports (position+yaw): " + ", ".join(f"[{s}](reference_estimates/{s}/report.md)" for s in per_seq)]
    (ROOT / "docs" / "reference_estimates.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
