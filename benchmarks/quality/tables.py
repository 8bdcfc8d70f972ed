"""The results as markdown tables: per scene, and the claims across scenes."""

from __future__ import annotations

import math

from benchmarks.quality.claims import CLAIMS, MEASURES
from benchmarks.scenes import HEAD_CREDIT
from polarface.io.eval_scores import GroupMeans


def fmt(v, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.{digits}f}"


# a group without frames (not in the eval report): every cell "—"
_NO_FRAMES = GroupMeans(frames=0, psnr=math.nan, ssim=math.nan, flip=math.nan, lpips=None)


def format_markdown(results: dict) -> str:
    """results.md: a table of held-out scores and one of texture scores per scene (each scene's "methods":
    name -> `MethodScores`), the claims per scene and, with several scenes, across them."""
    m = results["machine"]
    lines = [f"## Quality benchmark, suite `{results['suite']}`", "",
             f"{results['description']}. Measured {results['date']} on {m['machine']} ({m['cpus']} CPUs), "
             f"device {m['device']}{' (' + m['gpu'] + ')' if m.get('gpu') else ''}, torch {m['torch']}.", ""]
    for s in results.get("skipped", []):
        lines.append(f"Skipped: {s}.")
    for scene, entry in results["scenes"].items():
        meth = entry["methods"]
        lines += [f"### Scene `{scene}`", ""]
        if scene.startswith("lee-perry-smith"):
            lines += [f"Data: {HEAD_CREDIT}.", ""]
        lines += ["Held-out frames (masked, sRGB display values; means over frames):", "",
                  "| method | PSNR co-located | PSNR novel light | PSNR all | SSIM all | FLIP all | LPIPS all | fit s |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, s in meth.items():
            h, a = s.held_out, s.held_out.all or _NO_FRAMES
            lines.append(f"| {name} | {fmt((h.co_located or _NO_FRAMES).psnr)} | {fmt((h.novel or _NO_FRAMES).psnr)} "
                         f"| {fmt(a.psnr)} | {fmt(a.ssim, 4)} | {fmt(a.flip, 4)} "
                         f"| {fmt(a.lpips, 4)} | {fmt(s.fit_seconds, 0)} |")
        reasons = {s.lpips_reason for s in meth.values() if s.lpips_reason}
        if reasons:
            lines += ["", f"LPIPS not computed: {sorted(reasons)[0]}."]
        lines += ["", "Textures against the ground truth, over the texels the full method covers:", "",
                  "| method | albedo PSNR | albedo PSNR (best gain) | albedo rel. err | normal mean° | normal median° "
                  "| gain corr | gain rel. err | leak k_s | leak k_s detail | leak normal | HF err albedo | HF err normal "
                  "| HF energy albedo | HF energy normal |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for name, s in meth.items():
            m = s.measures
            t, lk, sh = m.textures, m.leakage, m.sharpness
            lines.append(
                f"| {name} | {fmt(t.albedo_psnr)} | {fmt(m.albedo_psnr_scaled)} | {fmt(t.albedo_mean_rel_error, 4)} "
                f"| {fmt(t.normal_mean_deg)} | {fmt(t.normal_median_deg)} | {fmt(t.gain_correlation, 3)} "
                f"| {fmt(t.gain_rel_error, 3)} | {fmt(lk.gain.correlation, 3)} "
                f"| {fmt(lk.gain_detail.correlation, 3)} | {fmt(lk.normal_detail.correlation, 3)} "
                f"| {fmt(sh.albedo.band_rel_error, 3)} | {fmt(sh.normal.band_rel_error, 3)} "
                f"| {fmt(sh.albedo.energy_ratio, 3)} | {fmt(sh.normal.energy_ratio, 3)} |")
        if entry["claims"]:
            lines += ["", "The paper's claims (margin > 0: the method is worse than the reference, as claimed; "
                      "|margin| ≤ the measure's resolution — 0.2 dB, 0.05 in a correlation, 0.02 in a band error — "
                      "is within noise):", "",
                      "| claim | method | vs | measure | method | reference | margin | holds |", "|---|---|---|---|---|---|---|---|"]
            for c in entry["claims"]:
                holds = {"yes": "yes", "no": "**no** (finding)", "within noise": "within noise (finding)"}.get(
                    c["verdict"], "—")
                lines.append(f"| {c['claim']} | {c['method']} | {c['reference']} | {c['label']} "
                             f"| {fmt(c['method_value'], 3)} | {fmt(c['reference_value'], 3)} | {fmt(c['margin'], 3)} "
                             f"| {holds} |")
        lines.append("")
    if len(results["scenes"]) > 1:
        lines += format_claims_summary(results)
    for n in results.get("notes", []):
        lines.append(f"Note: {n}.")
    return "\n".join(lines)


_VERDICT = {"yes": "yes", "no": "**no**", "within noise": "noise", "not measured": "—"}


def format_claims_summary(results: dict) -> list[str]:
    """One table, a row a claim and a column a scene: verdict (margin), as the per-scene claims tables."""
    scenes = list(results["scenes"])
    by_scene = {sc: {(c["method"], c["reference"], c["measure"]): c for c in results["scenes"][sc]["claims"]}
                for sc in scenes}
    lines = ["### The paper's claims across scenes", "",
             "Verdict (margin by which the method is worse than the reference, in the measure's unit; > 0 is "
             "what the paper claims; \"noise\": within the measure's resolution):", "",
             "| claim | method | vs | measure | " + " | ".join(scenes) + " |",
             "|---|---|---|---|" + "---|" * len(scenes)]
    for method, ref, key, text in CLAIMS:
        cells = []
        for sc in scenes:
            c = by_scene[sc].get((method, ref, key))
            cells.append("—" if c is None else f"{_VERDICT.get(c['verdict'], c['verdict'])} ({fmt(c['margin'], 3)})")
        if any(c != "—" for c in cells):
            lines.append(f"| {text} | {method} | {ref} | {MEASURES[key][0]} | " + " | ".join(cells) + " |")
    return lines + [""]
