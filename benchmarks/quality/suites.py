"""Suites (quick, full): which scenes and methods, and each method's configuration."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from polarface.config import ABLATIONS, FitConfig, make_config, with_overrides
from polarface.jobs.baselines import BASELINES
from polarface.optim.prior_choice import AUTO_CHOICES

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "results"
QUICK_ITERATIONS = 100  # per level, fixed (min = max) in the quick suite


@dataclass(frozen=True)
class Suite:
    name: str
    scenes: tuple[str, ...]
    methods: tuple[str, ...]  # ABLATIONS keys and BASELINES, "full" first
    synth_preset: str
    head_preset: str
    description: str
    only: dict | None = None  # method -> the scenes it runs on (default: every scene)

    def config(self, scene: str, device: str) -> FitConfig:
        """The full method's configuration for a scene of this suite."""
        if self.name == "views":  # the CPU's `reconstruct` default for the tiny capture: --preset fast, 512²
            return make_config("fast", resolution=512, device=device)
        if self.name in ("quick", "calibration", "clipping"):
            return make_config("smoke", max_iterations=QUICK_ITERATIONS, min_iterations=QUICK_ITERATIONS,
                               window=50, device=device)
        if scene.startswith("lee-perry-smith"):
            return make_config("fast", device=device)
        return make_config("smoke", device=device)


# Variants that also change the capture: method -> (ablation, the only polarization trained on). The paper
# words Fig. 9 as "optimizing textures without cross-polarization will leak specular information into
# the diffuse texture"; ABLATIONS["joint"] keeps the cross-polarized frames in its one step.
DERIVED = {"joint_parallel_only": ("joint", "parallel")}
DERIVED_DESCRIPTIONS = {"joint_parallel_only": "one joint step on the parallel-polarized training frames only "
                                               "(no cross-polarization), the paper's Fig. 9 wording"}
# Calibration variants (issue 14): the full method with a reconstruct option, or on a capture whose
# attenuation map was recovered by `polarface calibrate flash` (benchmarks.scenes.calibrated_attenuation_capture).
OPTIONS = {"fit_exposure_wb": {"fit_exposure": "gain_wb"}, "calibrated_attenuation": {},
           "keep_clipped": {"drop_clipped": False}, "no_fill": {"fill_unseen": False},
           "gn": {"solver": "gn"}, "gn_no_prior": {"solver": "gn", "evidence_prior": 0.0},
           "falloff": {"fit_diffuse_falloff": True}, "gn_falloff": {"solver": "gn", "fit_diffuse_falloff": True},
           "views": {"normal_min_views": 3}, "gn_views": {"solver": "gn", "normal_min_views": 3},
           "gn_falloff_views": {"solver": "gn", "fit_diffuse_falloff": True, "normal_min_views": 3}}
# --normal-lowpass W (issue 10: the mesh carries the low frequencies) beside its baseline, both on the fast
# backend (the same sums as the reference, a few times faster). Measured not to help (docs/benchmarks.md),
# so not among the suite's default methods: they run when named (--methods), on the scenes `only` gives
LOWPASS_WEIGHTS = (3, 10, 30, 300)
OPTIONS |= {"gn_views_fast": {**OPTIONS["gn_views"], "backend": "fast"},
            "gn_falloff_views_fast": {**OPTIONS["gn_falloff_views"], "backend": "fast"}}
OPTIONS |= {f"{m}_lp{w}": {**OPTIONS[f"{m}_fast"], "normal_lowpass": float(w)}
            for m in ("gn_views", "gn_falloff_views") for w in LOWPASS_WEIGHTS}
OPTION_DESCRIPTIONS = {"fit_exposure_wb": "reconstruct --fit-exposure gain_wb (per-frame exposure and white balance)",
                       "calibrated_attenuation": "the full method with M recovered by `calibrate flash` from "
                                                 "synthetic flat-target photos instead of the true M",
                      "keep_clipped": "clipped pixels used as if they were true (reconstruct's default drops them)",
                      "no_fill": "texels no pixel saw keep their initial values (the default fills them by pull-push)",
                      "gn": "reconstruct --solver gn: damped Gauss-Newton, full passes, with the evidence prior",
                      "gn_no_prior": "--solver gn without the evidence prior (evidence_prior 0: the paper's loss alone)",
                      "falloff": "reconstruct --fit-diffuse-falloff: the diffuse fall-off β fitted with the diffuse maps",
                      "gn_falloff": "reconstruct --solver gn --fit-diffuse-falloff",
                      "views": "reconstruct --normal-min-views 3: a texel fewer than 3 of a step's frames see keeps "
                               "its level's starting normal (flat at the first level)",
                      "gn_views": "reconstruct --solver gn --normal-min-views 3",
                      "gn_falloff_views": "reconstruct --solver gn --fit-diffuse-falloff --normal-min-views 3"}
OPTION_DESCRIPTIONS |= {f"{m}_fast": OPTION_DESCRIPTIONS[m] + " --backend fast" for m in ("gn_views", "gn_falloff_views")}
OPTION_DESCRIPTIONS |= {f"{m}_lp{w}": OPTION_DESCRIPTIONS[m] + f" --backend fast --normal-lowpass {w}"
                        for m in ("gn_views", "gn_falloff_views") for w in LOWPASS_WEIGHTS}
LOWPASS_METHODS = {m: tuple(f"{m}{s}" for s in ("_fast",) + tuple(f"_lp{w}" for w in LOWPASS_WEIGHTS))
                   for m in ("gn_views", "gn_falloff_views")}
# The evidence prior's weight (issue 10, docs/benchmarks.md "The evidence prior's weight"): every `gn` configuration
# of the mismatch scenes on the fast backend, with the default weight (`_fast`), another (`_epW`: --evidence-prior W),
# the weight scaled by each texel's views (`_pvV`: --evidence-prior-views V); gn_holdall holds every normal (the mesh's).
# Run when named (--methods), on the scenes named (--scenes).
PRIOR_BASES = {"gn": ({"solver": "gn"}, "--solver gn"),
               "gnv": ({"solver": "gn", "normal_min_views": 3}, "--solver gn --normal-min-views 3"),
               "gf": ({"solver": "gn", "fit_diffuse_falloff": True}, "--solver gn --fit-diffuse-falloff"),
               "gfv": ({"solver": "gn", "fit_diffuse_falloff": True, "normal_min_views": 3},
                       "--solver gn --fit-diffuse-falloff --normal-min-views 3")}
PRIOR_WEIGHTS = {"_fast": ({}, ""), **{f"_ep{w:g}": ({"evidence_prior": w}, f" --evidence-prior {w:g}") for w in (0.03, 0.1, 0.2, 1.0)},
                 **{f"_pv{v}": ({"evidence_prior_views": float(v)}, f" --evidence-prior-views {v}") for v in (10, 30)},
                 "_ep0.1_lp3": ({"evidence_prior": 0.1, "normal_lowpass": 3.0}, " --evidence-prior 0.1 --normal-lowpass 3"),
                 # the normal map's prior at 0.1, the other maps' at 0.01 (--evidence-prior 0.01/0.1), and the reverse
                 "_epn0.1": ({"evidence_prior_normal": 0.1}, " --evidence-prior 0.01/0.1"),
                 "_ep0.1n0.01": ({"evidence_prior": 0.1, "evidence_prior_normal": 0.01}, " --evidence-prior 0.1/0.01"),
                 # other fixed lobe exponents than the paper's (12, 48): whether fitting them would pay (config.json only)
                 **{f"_ep0.1_lobe{p}": ({"evidence_prior": 0.1, "lobe_exponents": (float(p), 4.0 * p)},
                                        f" --evidence-prior 0.1, lobe exponents ({p}, {4 * p}) in config.json") for p in (8, 20)},
                 "_auto": ({"evidence_prior_choices": AUTO_CHOICES}, " --evidence-prior auto"),
                 # auto before the normal map's own weight: two candidates, every map alike
                 "_auto2": ({"evidence_prior_choices": (0.01, 0.1)}, " --evidence-prior 0.01,0.1"),
                 # the candidates' fits at a looser tolerance (ScheduleConfig.gn_choice_rel_tol; no CLI option)
                 "_auto_loose": ({"evidence_prior_choices": AUTO_CHOICES, "gn_choice_rel_tol": 1e-2},
                                 " --evidence-prior auto, choosing at gn_choice_rel_tol 1e-2"),
                 "_auto2_loose": ({"evidence_prior_choices": (0.01, 0.1), "gn_choice_rel_tol": 1e-2},
                                  " --evidence-prior 0.01,0.1, choosing at gn_choice_rel_tol 1e-2")}
PRIOR_METHODS = {f"{b}{w}": ({**bo, **wo, "backend": "fast"}, f"reconstruct {bd}{wd} --backend fast")
                 for b, (bo, bd) in PRIOR_BASES.items() for w, (wo, wd) in PRIOR_WEIGHTS.items()}
# --solver gn run far past its stopping rule (issue 10: is gn's normal map on the synthetic capture a matter of stopping?)
PRIOR_METHODS["gn_tight"] = ({"solver": "gn", "backend": "fast", "gn_rel_tol": 1e-5, "gn_iterations": 200},
                             "reconstruct --solver gn --backend fast, gn_rel_tol 1e-5 and up to 200 passes a level")
PRIOR_METHODS["gn_tight_ep0.001"] = ({**PRIOR_METHODS["gn_tight"][0], "evidence_prior": 0.001},
                                     PRIOR_METHODS["gn_tight"][1] + ", --evidence-prior 0.001")
PRIOR_METHODS["gn_holdall"] = ({"solver": "gn", "normal_min_views": 1000, "backend": "fast"},
                               "reconstruct --solver gn --normal-min-views 1000 --backend fast (every normal held: the mesh's)")
# the CLI's default since 2026-12-21: adam, or gfv_auto's settings where the median texel is seen by fewer than 3 frames
PRIOR_METHODS["auto"] = ({"solver": "auto"}, "reconstruct --solver auto (the CLI's default): gn --fit-diffuse-falloff "
                         "--normal-min-views 3 --evidence-prior auto --backend fast where the median texel at the last "
                         "level is seen by fewer than 3 frames, else adam")
OPTIONS |= {m: o for m, (o, _) in PRIOR_METHODS.items()}
OPTION_DESCRIPTIONS |= {m: d for m, (_, d) in PRIOR_METHODS.items()}
VARIANTS = tuple(ABLATIONS) + tuple(DERIVED) + tuple(OPTIONS)  # full, no_attenuation, ..., joint_parallel_only, ...
SUITES = {
    "quick": Suite("quick", ("synthetic-clean",),
                   ("full", "no_attenuation", "no_fresnel", "joint", "finest_only", "finest_only_trilinear", "video_only")
                   + BASELINES,
                   "tiny", "small",
                   "tiny synthetic capture, noise free; `smoke` preset with a fixed 100 iterations a level "
                   "(64 → 128 → 256); the variants the paper makes claims about, and the baselines"),
    "full": Suite("full", ("synthetic-clean", "synthetic-noisy", "lee-perry-smith"),
                  tuple(m for m in VARIANTS if m != "fit_exposure_wb") + BASELINES,  # (no jitter in these scenes)
                  "tiny", "small",
                  "tiny synthetic capture noise free and noisy/8-bit (`smoke` preset, its convergence rule), and "
                  "the Lee Perry-Smith head (`small` head preset, `fast` preset 256 → 1024); every variant, "
                  "every baseline"),
    "clipping": Suite("clipping", ("synthetic-clean", "synthetic-clipped"), ("full", "keep_clipped", "no_fill"),
                      "tiny", "small",
                      "tiny synthetic capture (quick-suite schedule), and the same overexposed x1.3 so that the "
                      "brightest skin and the highlights clip (issue 10): clipped pixels dropped (default) vs used, "
                      "thin-evidence texels filled by pull-push (default) vs left at their initial values",
                      only={"keep_clipped": ("synthetic-clipped",)}),
    "convergence": Suite("convergence", ("synthetic-clean", "lee-perry-smith-exact"),
                         ("full", "gn", "gn_no_prior") + BASELINES, "tiny", "small",
                         "issue 10's first finding: captures rendered by the paper's model exactly (no noise, 16-bit), "
                         "the tiny synthetic one and the head scan with few frames (8 photos + 16 video frames per "
                         "polarization); the paper's Adam schedule (smoke / fast preset, its convergence rule) vs "
                         "--solver gn, with and without the evidence prior; the baselines (flat normals)",
                         only={"gn_no_prior": ("synthetic-clean",)}),
    "mismatch": Suite("mismatch", ("lee-perry-smith-lambert", "lee-perry-smith-skin", "lee-perry-smith-skin-bounce",
                                   "lee-perry-smith-short"),
                      ("full", "gn", "falloff", "gn_falloff", "gn_falloff_views", "views", "gn_views") + BASELINES,
                      "tiny", "small",
                      "issue 10's findings 2 and 3: the head scan with few frames rendered by worlds that are not "
                      "the paper's model (benchmarks/world.py: Lambertian or Fresnel-transmission diffuse, GGX "
                      "specular, constant ambient; the latter also with one bounce of interreflection, "
                      "benchmarks/bounce.py; sensor noise, 8-bit), and a very short capture (6 photos per "
                      "polarization, no video) in the paper's model; the Adam schedule (`fast`) vs --solver gn, "
                      "with and without --fit-diffuse-falloff and --normal-min-views 3, beside the baselines (delit "
                      "albedo, flat normals)",
                      only={"gn": ("lee-perry-smith-lambert", "lee-perry-smith-skin", "lee-perry-smith-short"),
                            "falloff": ("lee-perry-smith-lambert", "lee-perry-smith-skin"),
                            "gn_falloff": ("lee-perry-smith-lambert", "lee-perry-smith-skin",
                                           "lee-perry-smith-skin-bounce"),
                            "gn_falloff_views": ("lee-perry-smith-lambert", "lee-perry-smith-skin",
                                                 "lee-perry-smith-skin-bounce"),
                            "views": ("lee-perry-smith-short",), "gn_views": ("lee-perry-smith-short",),
                            **{m: ("lee-perry-smith-short",) for m in LOWPASS_METHODS["gn_views"]},
                            **{m: ("lee-perry-smith-lambert",) for m in LOWPASS_METHODS["gn_falloff_views"]}}),
    "views": Suite("views", ("synthetic-clean",), ("full", "gfv_auto", "auto") + BASELINES, "tiny", "small",
                   "--solver auto's rule on the tiny synthetic capture fitted at 512² (`fast` preset; what "
                   "`reconstruct --resolution auto` picks for it on a CPU), where the median texel is seen by one "
                   "frame: Adam vs gn with the few-views settings vs --solver auto (at 256², median 4 views: the "
                   "convergence suite)"),
    "calibration": Suite("calibration", ("synthetic-clean", "synthetic-jitter"),
                         ("full", "no_attenuation", "calibrated_attenuation", "fit_exposure_wb"), "tiny", "small",
                         "tiny synthetic capture (quick-suite schedule): M recovered by `calibrate flash` vs the true "
                         "M vs M = 1; and with ±1/3 stop / white-balance jitter, --fit-exposure gain_wb vs off",
                         only={"no_attenuation": ("synthetic-clean",), "calibrated_attenuation": ("synthetic-clean",),
                               "fit_exposure_wb": ("synthetic-jitter",)}),
}


def variant_config(base: FitConfig, name: str) -> FitConfig:
    """The full method's configuration with an ablation switched on. `finest_only[_trilinear]` fits one level, so it
    gets the full method's total iteration budget (levels × per level, for min and max alike)."""
    if name in OPTIONS:
        return with_overrides(base, OPTIONS[name])  # schedule fields may be given flat
    cfg = replace(base, **ABLATIONS[DERIVED[name][0] if name in DERIVED else name])
    if name in ("finest_only", "finest_only_trilinear"):
        k = len(base.levels())
        s = base.schedule
        cfg = replace(cfg, schedule=replace(s, max_iterations=s.max_iterations * k, min_iterations=s.min_iterations * k))
    return cfg
