"""The bundled ``graspsam_default`` model, reproducibly: one command per stage.

    python scripts/default_model.py annotate    # physics of every set into the committed manifests
    python scripts/default_model.py data        # the train + held-out test sets rendered from them
    python scripts/default_model.py pretrain    # stage 1: promptable segmentation of a fresh SAM
    python scripts/default_model.py train       # stage 2: GraspSAM on the frozen stage-1 SAM
    python scripts/default_model.py finetune    # stage 2b: stage 2 continued on plain + far renders
    python scripts/default_model.py baselines   # two-stage GG-CNN and GR-ConvNet, same data and budget
    python scripts/default_model.py outcome     # the grasp-outcome model that reranks grasps (trials)
    python scripts/default_model.py bundle      # the trained model into src/graspsam/weights/ (keeps the old)
    python scripts/default_model.py eval        # grasp success (Base/New/H) + physical sim eval, one table
    python scripts/default_model.py real        # grasp success on the real validation photographs
    python scripts/default_model.py card        # write weights/MODEL_CARD.md from the recorded results

Every stage reads its recipe from ``configs/default_model/*.yaml`` and writes under ``runs/default_model``
(data under ``data_sim/``); ``--dry-run`` prints the commands instead of running them. See
docs/default_model.md for the recipe, the measured results and their limits.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs" / "default_model"
RUNS = Path("runs/default_model")
WEIGHTS = REPO / "src" / "graspsam" / "weights"
BUNDLE_NAME = "graspsam_default"
BASELINES = ("ggcnn", "grconvnet")


def _graspsam_cli() -> list[str]:
    return [sys.executable, "-m", "graspsam.apps.cli"]


def _run(cmd: list[str], dry_run: bool) -> None:
    print("+", shlex.join(cmd), flush=True)
    if not dry_run:
        subprocess.run(cmd, check=True)


def _data_config() -> dict[str, Any]:
    return yaml.safe_load((CONFIGS / "data.yaml").read_text())


# --------------------------------------------------------------------------- stages
def _manifest_path(cfg: dict[str, Any], name: str) -> Path:
    spec = cfg["sets"][name]
    return REPO / cfg["manifests"] / f"{spec.get('manifest', name)}.jsonl.gz"


def stage_annotate(args: argparse.Namespace) -> None:
    """The physics of every set into its committed manifest (resumable: a rerun finishes the rest)."""
    cfg = _data_config()
    for name, spec in cfg["sets"].items():
        if "manifest" in spec:  # a prefix of another set's scenes: no physics of its own
            continue
        cmd = [*_graspsam_cli(), "sim", "annotate", str(_manifest_path(cfg, name)), "--kind", spec["kind"],
               "--scenes", str(spec["scenes"]), "--seed", str(spec["seed"]), "--split", spec["split"],
               "--candidates", str(spec["candidates"]), "--image-size", str(cfg["image_size"]),
               "--workers", str(args.workers or cfg["workers"]), "--quiet",
               "--json", str(RUNS / "annotate" / f"{name}.json")]
        if not args.dry_run:
            (RUNS / "annotate").mkdir(parents=True, exist_ok=True)
        _run(cmd, args.dry_run)


def stage_data(args: argparse.Namespace) -> None:
    """Every set rendered from its manifest: the training sets with the recipe's appearance, the test
    sets plain (so their figures compare across models and versions)."""
    import time

    cfg = _data_config()
    default_appearance = args.appearance or cfg["train_appearance"]
    for name, spec in cfg["sets"].items():
        # A set's own `appearance:` (another look of the same scenes) wins over the recipe's default
        # for training sets; the test sets are always plain.
        appearance = spec.get("appearance") or (default_appearance if name.startswith("train_") else "plain")
        if (REPO / appearance).is_file():
            appearance = str(REPO / appearance)
        # --overwrite: data_sim/ belongs to the recipe, and a set rendered with another appearance
        # must be replaced, not mixed with (render refuses any other folder).
        cmd = [*_graspsam_cli(), "sim", "render", str(_manifest_path(cfg, name)), "--out", spec["out"],
               "--workers", str(args.workers or cfg["workers"]), "--quiet", "--overwrite",
               "--json", str(RUNS / "data" / f"{name}.json")]
        if "scenes" in spec and "manifest" in spec:
            cmd += ["--scenes", str(spec["scenes"])]
        if appearance != "plain":
            cmd += ["--appearance", appearance, "--seed", str(cfg["train_render_seed"])]
        if not args.dry_run:
            (RUNS / "data").mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        _run(cmd, args.dry_run)
        if not args.dry_run:
            print(f"  {name}: {time.perf_counter() - t0:.1f} s", flush=True)


def stage_pretrain(args: argparse.Namespace) -> None:
    from graspsam.training.segmentation import PretrainConfig, pretrain

    config = PretrainConfig.from_yaml(CONFIGS / "pretrain.yaml")
    print(f"+ pretrain {config}", flush=True)
    if not args.dry_run:
        print(json.dumps(pretrain(config), indent=2))


def stage_train(args: argparse.Namespace) -> None:
    _run([*_graspsam_cli(), "train", str(CONFIGS / "graspsam.yaml"), *args.overrides], args.dry_run)


def _finetune_overrides(name: str = "finetune.yaml") -> tuple[Path, list[str]]:
    """A continuation config (``finetune.yaml``, ``<baseline>_finetune.yaml``): the config it continues
    and its overrides as ``key=value`` strings."""
    spec = yaml.safe_load((CONFIGS / name).read_text())
    return CONFIGS / spec["config"], [f"{k}={json.dumps(v) if isinstance(v, list) else v}"
                                       for k, v in spec["overrides"].items()]


def _train_continuation(name: str, args: argparse.Namespace) -> None:
    """``graspsam train`` of a continuation config (``finetune.yaml``, ``<baseline>_finetune.yaml``)."""
    config, overrides = _finetune_overrides(name)
    _run([*_graspsam_cli(), "train", str(config), *overrides, *args.overrides], args.dry_run)


def stage_finetune(args: argparse.Namespace) -> None:
    """Stage 2b: stage 2's export continued on both looks of the training scenes (``finetune.yaml``)."""
    _train_continuation("finetune.yaml", args)


def _continued_run(name: str) -> Path:
    """The run folder of a continuation config (``finetune.yaml``, ``<baseline>_finetune.yaml``)."""
    return Path(yaml.safe_load((CONFIGS / name).read_text())["overrides"]["trainer.output_dir"])


def _bundled_run() -> Path:
    """The run folder the bundle is made from: stage 2b's (``finetune.yaml``'s output)."""
    return _continued_run("finetune.yaml")


def stage_baselines(args: argparse.Namespace) -> None:
    """Each baseline trained (``<arch>.yaml``), then continued for stage 2b's wall-clock
    (``<arch>_finetune.yaml``), so it gets GraspSAM's stage 2 + 2b budget."""
    for arch in BASELINES:
        _run([*_graspsam_cli(), "train", str(CONFIGS / f"{arch}.yaml"), *args.overrides], args.dry_run)
        _train_continuation(f"{arch}_finetune.yaml", args)


def stage_outcome(args: argparse.Namespace) -> None:
    from graspsam.training.grasp_outcome import OutcomeTrainConfig, train_grasp_outcome

    config = OutcomeTrainConfig.from_yaml(CONFIGS / "outcome.yaml")
    print(f"+ grasp-outcome model {config}", flush=True)
    if not args.dry_run:
        metrics = train_grasp_outcome(config)
        print(json.dumps({k: v for k, v in metrics.items() if k != "history"}, indent=2))


def _eval_config() -> dict[str, Any]:
    return yaml.safe_load((CONFIGS / "eval.yaml").read_text())


ROWS = {
    "graspsam": "GraspSAM (ours, bundled)",
    "ggcnn": "GG-CNN (two-stage)",
    "grconvnet": "GR-ConvNet (two-stage)",
    "oracle": "oracle (ground truth)",
    "graspsam_rerank": "GraspSAM + outcome reranker",
    "ggcnn_rerank": "GG-CNN + outcome reranker",
    "grconvnet_rerank": "GR-ConvNet + outcome reranker",
    "graspsam_previous": "GraspSAM (previous bundle)",
    "graspsam_plain": "GraspSAM (stage 2 only, plain renders)",
}
OUTCOME_NAME = "grasp_outcome_default"
LABELS = {"graspsam": "GraspSAM", "ggcnn": "GG-CNN", "grconvnet": "GR-ConvNet"}


def _models(cfg: dict[str, Any]) -> dict[str, tuple[str, dict[str, Any]]]:
    """Model key -> (detector spec, build kwargs). The baselines segment with the stage-1 SAM; the
    ``*_rerank`` rows are the same detectors with their grasps reranked by the grasp-outcome model."""
    sam = {"sam_backbone": cfg["sam_backbone"], "sam_checkpoint": cfg["sam_checkpoint"]}
    rerank = {"rerank": cfg["outcome"]}
    # The model a bundle replaced (kept by the bundle stage), scored beside the new one: before / after.
    previous = ({"graspsam_previous": (cfg["previous"], {})}
                if cfg.get("previous") and Path(cfg["previous"]).exists() else {})
    # Stage 2's model (plain renders only), where it is: what stage 2b's randomised renders add to it.
    plain = ({"graspsam_plain": (cfg["plain"], {})}
             if cfg.get("plain") and Path(cfg["plain"]).exists() else {})
    return {
        **previous,
        **plain,
        "graspsam": (cfg["graspsam"], {}),
        "ggcnn": (cfg["ggcnn"], sam),
        "grconvnet": (cfg["grconvnet"], sam),
        "oracle": ("oracle", {}),
        "graspsam_rerank": (cfg["graspsam"], rerank),
        "ggcnn_rerank": (cfg["ggcnn"], {**sam, **rerank}),
        "grconvnet_rerank": (cfg["grconvnet"], {**sam, **rerank}),
    }


def stage_eval(args: argparse.Namespace) -> None:
    """Per model: grasp success on the test sets and the sim eval report, each saved as JSON under
    ``runs/default_model/eval``; then the table of every model that has both (``results.md``)."""
    from graspsam.evaluation.engine import evaluate, format_table
    from graspsam.evaluation.test_sets import build_test_set, read_test_sets
    from graspsam.inference.detector_registry import build_detector
    from graspsam.utils.io import write_json

    cfg = _eval_config()
    test_sets = read_test_sets(CONFIGS / "eval.yaml")  # what `graspsam eval --data eval.yaml` scores
    out = RUNS / "eval"
    out.mkdir(parents=True, exist_ok=True)
    models = _models(cfg)
    selected = args.models.split(",") if args.models else list(models)
    unknown = sorted(set(selected) - set(models))
    if unknown:
        raise SystemExit(f"--models: unknown {unknown}; choose from {sorted(models)}")
    for key in selected:
        spec, kwargs = models[key]
        grasp_file = out / f"grasp_{key}.json"
        # The reranker reads metric depth and the camera: its rows get the test sets' rendered depth
        # (the other rows are RGB only, as the paper's protocol).
        depth = "perfect" if "rerank" in kwargs else None
        if args.dry_run:
            print(f"+ grasp success of {key} on {', '.join(cfg['test_sets'])}"
                  f"{' (with depth)' if depth else ''} -> {grasp_file}")
        elif not (args.reuse and grasp_file.is_file()):
            det = build_detector(spec, **kwargs)
            fresh, per_set = [], {}
            for set_name, set_spec in test_sets.items():
                res = evaluate(det, build_test_set(set_spec, depth), prompt=cfg["prompt"], seed=cfg["seed"],
                               top_k=(1,), dataset_name=set_name)
                res.model = key
                fresh.append(res)
                per_set[set_name] = res.to_dict()
            print(format_table(fresh), flush=True)
            write_json(per_set, str(grasp_file))
        for seed, margin, sim_file in _sim_runs(cfg, key):
            if args.skip_sim or (args.reuse and sim_file.is_file()):
                continue
            cmd = [*_graspsam_cli(), "sim", "eval", "--model", spec, "--scenes", str(cfg["sim_scenes"]),
                   "--seed", str(seed), "--image-size", str(cfg["sim_image_size"]), "--quiet",
                   "--opening-margin", str(margin), "--json", str(sim_file)]
            for name, value in kwargs.items():
                cmd += ["--model-arg", f"{name}={json.dumps(value)}"]
            _run(cmd, args.dry_run)
    if args.dry_run:
        return

    grasp_results: dict[str, Any] = {}
    sim_results: dict[float, dict[str, Any]] = {}  # opening margin -> row -> pooled report
    for key in models:
        if (out / f"grasp_{key}.json").is_file():
            grasp_results[ROWS[key]] = json.loads((out / f"grasp_{key}.json").read_text())
        by_margin: dict[float, list[dict[str, Any]]] = {}
        for _, margin, sim_file in _sim_runs(cfg, key):
            if sim_file.is_file():
                by_margin.setdefault(margin, []).append(json.loads(sim_file.read_text()))
        for margin, reports in by_margin.items():
            if len(reports) == len(cfg["sim_seeds"]):  # a row is shown only with every seed's scenes
                sim_results.setdefault(margin, {})[ROWS[key]] = _pooled(reports)

    clearance = float(cfg.get("sim_clearance") or 0.0)
    summary = {"prompt": cfg["prompt"], "seed": cfg["seed"], "sim_seeds": cfg["sim_seeds"],
               "sim_clearance_m": cfg.get("sim_clearance"), "grasp_success": grasp_results,
               "sim_eval": sim_results.get(0.0, {}),
               "sim_eval_clearance": sim_results.get(clearance, {}) if clearance else {}}
    write_json(summary, str(out / "results.json"))
    (out / "results.md").write_text(_markdown(grasp_results, summary["sim_eval"],
                                              summary["sim_eval_clearance"], cfg) + "\n")
    print((out / "results.md").read_text())
    paired = _paired(cfg)
    write_json(paired, str(out / "paired.json"))
    (out / "paired.md").write_text(_paired_markdown(paired, cfg) + "\n")
    print((out / "paired.md").read_text())


# GraspSAM's rows against the baselines' rows of the same pipeline, for the paired comparison.
PAIRED = (("graspsam", "graspsam_previous"), ("graspsam", "graspsam_plain"), ("graspsam", "ggcnn"),
          ("graspsam", "grconvnet"),
          ("graspsam_rerank", "ggcnn_rerank"), ("graspsam_rerank", "grconvnet_rerank"))


def _paired(cfg: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per pair of rows (``PAIRED``) and test set, and for sim eval (the ``sim_seeds`` pooled, openings
    as predicted): the exact McNemar comparison on the same samples / attempts. A set is left out where
    either row's results are missing or older than per-sample outcomes."""
    from graspsam.evaluation.paired import compare_reports

    out: dict[str, dict[str, Any]] = {}
    for a, b in PAIRED:
        cells: dict[str, Any] = {}
        files = [RUNS / "eval" / f"grasp_{key}.json" for key in (a, b)]
        if all(f.is_file() for f in files):
            ga, gb = (json.loads(f.read_text()) for f in files)
            for name in cfg["test_sets"]:
                if name in ga and name in gb and "per_sample" in ga[name] and "per_sample" in gb[name]:
                    cells[name] = compare_reports([ga[name]], [gb[name]])["all"].to_dict()
        sims = [[f for _, margin, f in _sim_runs(cfg, key) if margin == 0.0] for key in (a, b)]
        if all(f.is_file() for side in sims for f in side):
            reports = [[json.loads(f.read_text()) for f in side] for side in sims]
            cells["sim_eval"] = compare_reports(*reports)["all"].to_dict()
        if cells:
            out[f"{a} vs {b}"] = {"a": ROWS[a], "b": ROWS[b], **cells}
    return out


def _paired_markdown(paired: dict[str, dict[str, Any]], cfg: dict[str, Any]) -> str:
    """``| GraspSAM (ours, bundled) | GR-ConvNet (two-stage) | 15 / 6 (p = 0.078) | ...``: per set, the
    items only GraspSAM's row got right, those only the baseline's did, and the exact McNemar p."""
    sets = [*cfg["test_sets"], "sim_eval"]
    lines = ["| model | against | " + " | ".join(sets) + " |", "|" + "---|" * (2 + len(sets))]
    for cells in paired.values():
        row = [f"{cells[s]['only_a']} / {cells[s]['only_b']} (p = {cells[s]['p_value']:.3f})"
               if s in cells else "-" for s in sets]
        lines.append(f"| {cells['a']} | {cells['b']} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def _pct(x: Any) -> str:
    if isinstance(x, dict):
        x = x.get("success_rate")
    return "-" if x is None else f"{100 * float(x):.1f}"


# The two groups of real photographs in eval.yaml, and the prefix of their reports in runs/default_model/eval:
# ``real_validation`` (to measure and to choose on) and ``real_test`` (kept aside to test what was chosen;
# optional, scored where its folders exist).
REAL_GROUPS = {"real_validation": "real_", "real_test": "real_test_"}


def _real_report(key: str, group: str = "real_validation") -> Path:
    return RUNS / "eval" / f"{REAL_GROUPS[group]}{key}.json"


def _missing_folders(specs: dict[str, str]) -> list[str]:
    roots = [spec.partition(":")[2] for spec in specs.values()]
    return [r for r in roots if not (REPO / r).exists() and not Path(r).exists()]


def stage_real(args: argparse.Namespace) -> None:
    """``graspsam eval`` of each model of ``real_models`` on the real validation photographs
    (``real_validation``), every prompt kind, top-1 and top-5; one JSON per model, then a table. The same
    on the photographs kept aside (``real_test``) where their folders exist."""
    cfg = _eval_config()
    out = RUNS / "eval"
    missing = _missing_folders(cfg["real_validation"])
    if missing and not args.dry_run:
        raise SystemExit(f"real: validation folders not found: {missing}")
    groups = ["real_validation"]
    if cfg.get("real_test"):
        absent = _missing_folders(cfg["real_test"])
        if absent:
            print(f"real: the kept-aside test folders {absent} are not here; scoring the validation "
                  "photographs only (eval.yaml, real_test, says where they come from)")
        else:
            groups.append("real_test")
    selected = args.models.split(",") if args.models else list(cfg["real_models"])
    unknown = sorted(set(selected) - set(cfg["real_models"]))
    if unknown:
        raise SystemExit(f"--models: unknown {unknown}; choose from {sorted(cfg['real_models'])}")
    for group in groups:
        for key in selected:
            report = _real_report(key, group)
            if args.reuse and report.is_file():
                continue
            cmd = [*_graspsam_cli(), "eval", *map(str, cfg["real_models"][key])]
            for spec in cfg[group].values():
                cmd += ["--data", spec]
            cmd += ["--splits", "all", "--prompt", ",".join(cfg["real_prompts"]),
                    "--top-k", ",".join(map(str, cfg["real_top_k"])), "--seed", str(cfg["seed"]),
                    "--quiet", "--json", str(report)]
            if not args.dry_run:
                out.mkdir(parents=True, exist_ok=True)
            _run(cmd, args.dry_run)
        if not args.dry_run:
            print(real_table(cfg, selected, group))


# Real-photograph rows paired on the same scenes: the bundle against the one it replaced and against
# each baseline, each as shipped and with its real-photograph settings.
REAL_PAIRED = (("graspsam", "graspsam_previous"), ("graspsam_zoom_tta", "graspsam_previous_zoom_tta"),
               ("graspsam", "graspsam_plain"), ("graspsam_zoom_tta", "graspsam_plain_zoom_tta"),
               ("graspsam", "ggcnn"), ("graspsam", "grconvnet"),
               ("graspsam_zoom_tta", "ggcnn_tta"), ("graspsam_zoom_tta", "grconvnet_tta"))


def real_paired(cfg: dict[str, Any], dataset: str = "cornell", group: str = "real_validation") -> str:
    """Markdown: per pair of ``REAL_PAIRED`` with both reports, per prompt kind, the scenes only the first
    row got right (top-1) / only the second did, and the exact McNemar p; empty when no pair has both."""
    from graspsam.evaluation.paired import compare_reports

    prompts = cfg["real_prompts"]
    lines = []
    for a, b in REAL_PAIRED:
        files = [_real_report(key, group) for key in (a, b)]
        if not all(f.is_file() for f in files):
            continue
        sides = [{r["prompt"]: r for r in json.loads(f.read_text())["results"] if r["dataset"] == dataset}
                 for f in files]
        cells = []
        for kind in prompts:
            if kind in sides[0] and kind in sides[1]:
                c = compare_reports([sides[0][kind]], [sides[1][kind]])["all"]
                cells.append(f"{c.only_a} / {c.only_b} (p = {c.p_value:.3f})")
            else:
                cells.append("-")
        lines.append(f"| `{a}` | `{b}` | " + " | ".join(cells) + " |")
    if not lines:
        return ""
    head = ["| model | against | " + " | ".join(prompts) + " |", "|---|---|" + "---|" * len(prompts)]
    return "\n".join(head + lines)


def real_table(cfg: dict[str, Any], keys: list[str], group: str = "real_validation") -> str:
    """Markdown: per model and set, the grasp success of each prompt kind, top-1 (top-5)."""
    # graspsam eval labels a FORMAT:ROOT set by its format
    names = {spec.partition(":")[0]: name for name, spec in cfg[group].items()}
    prompts = cfg["real_prompts"]
    lines = ["| model | set | n | " + " | ".join(f"{p} top-1 (top-5)" for p in prompts) + " |",
             "|---|---|---|" + "---|" * len(prompts)]
    for key in keys:
        path = _real_report(key, group)
        if not path.is_file():
            continue
        rows: dict[str, dict[str, Any]] = {}
        for r in json.loads(path.read_text())["results"]:
            rows.setdefault(r["dataset"], {})[r["prompt"]] = r
        for dataset, by_prompt in rows.items():
            n = next(iter(by_prompt.values()))["samples"]["all"]
            cells = []
            for p in prompts:
                rate = by_prompt[p]["rates"]["all"] if p in by_prompt else {}
                cells.append(f"{100 * rate['1']:.1f} ({100 * rate['5']:.1f})" if rate else "-")
            lines.append(f"| {key} | {names.get(dataset, dataset)} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def real_card_section(cfg: dict[str, Any]) -> str:
    """The model card's section on the real validation photographs (empty before the real stage ran)."""
    keys = [k for k in cfg["real_models"] if _real_report(k).is_file()]
    if not keys:
        return ""
    models = "; ".join(f"`{k}`: `graspsam eval {' '.join(map(str, cfg['real_models'][k]))}`" for k in keys)
    pairs = real_paired(cfg)
    first = next(iter(cfg["real_validation"]))
    paired = (f"\nPaired on the same {first} scenes (top-1; scenes only the first row got right / only "
              f"the second did; exact McNemar p):\n\n{pairs}\n") if pairs else ""
    return f"""
## Real photographs (validation)

Grasp success on real camera images the model never saw in training, top-1 (top-5), prompt seed 0,
`python scripts/default_model.py real` ({models}; `--splits all`). `cornell_val`: 49 Cornell scenes
(real objects and photographs); its mask, and so its clicks and box, is the union of the labelled
rectangles. `jacquard_samples`: the 4 views of the Jacquard sample set. Used to measure and to choose
(the far training renders' camera distances, the zoom, test-time augmentation), never to train, so
these figures are optimistic; 49 scenes make 2 scenes a difference of 4 points. `graspsam_previous`
is the bundle this one replaced, `graspsam_plain` stage 2's model (trained on the plain renders
only, the one stage 2b continues); the baselines segment with the stage-1 SAM and see the whole masked
image (no zoom).

{real_table(cfg, keys)}
{paired}{real_test_section(cfg)}"""


def real_test_section(cfg: dict[str, Any]) -> str:
    """The card's section on the real photographs kept aside (empty where none was scored)."""
    keys = [k for k in cfg["real_models"] if _real_report(k, "real_test").is_file()]
    if not cfg.get("real_test") or not keys:
        return ""
    pairs = real_paired(cfg, group="real_test")
    first = next(iter(cfg["real_test"]))
    paired = (f"\nPaired on the same {first} scenes (as above):\n\n{pairs}\n") if pairs else ""
    return f"""
## Real photographs kept aside (test)

The same models and settings on real photographs that no choice of the recipe looked at
(`real_test` in `configs/default_model/eval.yaml`): `cornell_test`, the 48 Cornell scenes
pcd0102-pcd0149, the rest of the public dataset's first folder. They test what the validation
photographs chose; nothing was changed after seeing them.

{real_table(cfg, keys, "real_test")}
{paired}"""


def _sim_runs(cfg: dict[str, Any], key: str) -> list[tuple[int, float, Path]]:
    """(scenario seed, opening margin in m, report file) of each sim eval run of one model: every seed
    of ``eval.yaml``'s ``sim_seeds``, as predicted and with its ``sim_clearance`` when that is set."""
    margins = [("", 0.0)]
    if cfg.get("sim_clearance"):
        margins.append(("_clearance", float(cfg["sim_clearance"])))
    return [(int(seed), margin, RUNS / "eval" / f"sim_eval_{key}_seed{seed}{suffix}.json")
            for seed in cfg["sim_seeds"] for suffix, margin in margins]


def _pooled(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """The pooled summary of one model's sim eval reports (``pool_reports``) without the per-object rows."""
    from graspsam.sim.evaluate import pool_reports

    pooled = pool_reports(reports)
    pooled.pop("per_object")
    return pooled


def _physical_cell(r: dict[str, Any] | None) -> str:
    """``53.5 [46.6-60.3] (63/100, 44/100)``: pooled rate, its 95 % interval, then each seed's count."""
    if r is None:
        return "-"
    lo, hi = r["interval_95"]
    seeds = ", ".join(f"{v['successes']}/{v['attempts']}" for v in r["per_seed"].values())
    return f"{_pct(r)} [{100 * lo:.1f}-{100 * hi:.1f}] ({seeds})"


def _markdown(grasp: dict[str, Any], sim: dict[str, Any], clearance: dict[str, Any],
              cfg: dict[str, Any]) -> str:
    sets = list(cfg["test_sets"])
    seeds = ", ".join(str(s) for s in cfg["sim_seeds"])
    head = ("| model | " + " | ".join(f"{s} Base | {s} New | {s} H" for s in sets)
            + f" | sim eval physical (seeds {seeds}) |")
    extra = bool(clearance)
    if extra:
        head += f" sim eval, +{100 * float(cfg['sim_clearance']):g} cm opening |"
    lines = [head, "|" + "---|" * (2 + 3 * len(sets) + extra)]
    rows = [row for row in ROWS.values() if row in grasp or row in sim]
    for row in rows:
        cells = []
        for s in sets:
            if row not in grasp:  # a physical-only row (the reranked detectors)
                cells += ["-", "-", "-"]
                continue
            r = grasp[row][s]
            n = r["samples"]
            cells += [f"{_pct(r['base'])} (n={n.get('base', 0)})", f"{_pct(r['new'])} (n={n.get('new', 0)})",
                      _pct(r["h"])]
        for results in (sim, clearance) if extra else (sim,):
            cells.append(_physical_cell(results.get(row)))
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def keep_previous(weights: Path, folder: Path) -> bool:
    """Keep the bundled model a new bundle replaces as a model folder (``eval.yaml``'s ``previous``), so
    the eval and real stages score before and after side by side. A folder kept already stays: a second
    bundle of the same run must not take the new model for the previous one. Returns whether it wrote."""
    bundled = weights / f"{BUNDLE_NAME}.safetensors"
    if folder.exists() or not bundled.is_file():
        print(f"previous bundle: {'kept already in ' + str(folder) if folder.exists() else 'none'}")
        return False
    folder.mkdir(parents=True)
    (folder / "model.safetensors").write_bytes(bundled.read_bytes())
    (folder / "config.json").write_text((weights / "config.json").read_text())
    print(f"previous bundle kept in {folder}")
    return True


def stage_bundle(args: argparse.Namespace) -> None:
    """Re-save the stage-2b export self-contained (frozen SAM included) as the package's default."""
    from graspsam.modeling.serialization import load_graspsam, save_graspsam

    export = _bundled_run() / "export"
    model = load_graspsam(export)
    extra = {"bundled_as": BUNDLE_NAME, "recipe": "scripts/default_model.py, configs/default_model/",
             "sam_pretrain": str(RUNS / "pretrain" / "metrics.json")}
    if args.dry_run:
        print(f"+ bundle {export} -> {WEIGHTS / (BUNDLE_NAME + '.safetensors')}")
        return
    keep_previous(WEIGHTS, RUNS / "previous")
    tmp = RUNS / "bundle"
    outcome = RUNS / "outcome" / "grasp_outcome.safetensors"
    if outcome.is_file():
        from graspsam.modeling.grasp_outcome import (
            bundled_outcome_path,
            load_grasp_outcome,
            save_grasp_outcome,
        )

        scorer = load_grasp_outcome(outcome)
        save_grasp_outcome(scorer, bundled_outcome_path(OUTCOME_NAME),
                           extra={**scorer.header, "bundled_as": OUTCOME_NAME,
                                  "recipe": "scripts/default_model.py outcome, configs/default_model/"})
        print(f"bundled {OUTCOME_NAME}: {bundled_outcome_path(OUTCOME_NAME)}")
    save_graspsam(model, tmp, self_contained=True, extra=extra)
    WEIGHTS.mkdir(parents=True, exist_ok=True)
    (WEIGHTS / f"{BUNDLE_NAME}.safetensors").write_bytes((tmp / "model.safetensors").read_bytes())
    (WEIGHTS / "config.json").write_text((tmp / "config.json").read_text())
    size = (WEIGHTS / f"{BUNDLE_NAME}.safetensors").stat().st_size
    print(f"bundled {BUNDLE_NAME}: {size / 1e6:.1f} MB in {WEIGHTS}")


def _outcome_text() -> str:
    """The card's paragraph on the ``+ outcome reranker`` rows, from the bundled outcome model's header."""
    from graspsam.modeling.grasp_outcome import bundled_outcome_path, load_grasp_outcome

    path = bundled_outcome_path(OUTCOME_NAME)
    if not path.is_file():
        return ""
    facts = load_grasp_outcome(path).header.get("training", {})
    trials = facts.get("trials", {})
    recipe = yaml.safe_load((CONFIGS / "outcome.yaml").read_text())
    views = ["the object's true mask"]
    if recipe.get("mask_model"):
        kinds = ", ".join(recipe.get("prompts", ["10points"]))
        views.append(f"the mask `{recipe['mask_model']}` predicts for its prompt ({kinds}), cut where the "
                     f"depth jumps")
    if recipe.get("bleed_negatives"):
        views.append("its mask united with a touching neighbour's, the neighbour's successful grasps "
                     "then counting as failures")
    seen = ("; every trial seen with " + ", with ".join(views)) if len(views) > 1 else ""
    prompt = (" The model also sees the prompt's clicks (a box: its centre), so it can keep to the part of "
              "a spread mask the user meant.") if recipe.get("prompt_channel") else ""
    tests = ", ".join(f"{v:.3f} on `{Path(k).name}`" for k, v in (facts.get("test_auc") or {}).items())
    text = (f"The `+ outcome reranker` rows execute the best grasp of the detector's 10 and 64 candidates "
            f"over its predicted mask, first cut where the depth jumps to the parts the clicks are on "
            f"(`graspsam.inference.depth_cut`; candidates centred off that mask go last), ranked by the "
            f"bundled `{OUTCOME_NAME}` "
            f"(`graspsam.inference.reranker`, `weights/outcome/`): a CNN on grasp-aligned depth crops "
            f"trained on the cluttered training scenes' simulated trials, successes and failures{seen} "
            f"({trials.get('train', '?')} crops; ROC AUC {facts.get('val_auc', float('nan')):.3f} on "
            f"the {trials.get('val', '?')} validation crops, {tests or 'no test set'} with true masks)."
            f"{prompt} It needs the "
            f"depth and the camera intrinsics: in these rows the grasp-success cells are measured with "
            f"the test sets' rendered depth and camera files (`graspsam eval --depth perfect --rerank`), "
            f"where the other rows see the RGB image only. The two baselines' rows run the same "
            f"pipeline on the same stage-1 SAM mask, and the grasp chosen is nearly always one sampled "
            f"over the mask rather than one of the detector's own, so the two rows nearly coincide. "
            f"These rows use the 10-click "
            f"prompts of the protocol; `docs/default_model.md` also gives the reranker's effect with one "
            f"click and with a box.")
    return textwrap.fill(text, width=104, break_on_hyphens=False)


def _near_horizontal(sim_files: list[Path]) -> str:
    """Share of sim eval reports' executed grasps within 30 deg of horizontal, as text."""
    if not all(f.is_file() for f in sim_files):
        return "n/a"
    logs = [json.loads(f.read_text())["attempt_log"] for f in sim_files]
    angles = [abs(a["grasp"]["angle_deg"]) for log in logs for a in log if a.get("grasp")]
    if not angles:
        return "n/a"
    return f"{100 * sum(x < 30 for x in angles) / len(angles):.0f} % (of {len(angles)})"


def _last_metrics(csv_path: Path) -> dict[str, str]:
    """The last logged value of every column of a Lightning CSV log."""
    import csv

    last: dict[str, str] = {}
    if csv_path.is_file():
        with csv_path.open() as f:
            for row in csv.DictReader(f):
                last.update({k: v for k, v in row.items() if v not in ("", None)})
    return last


def stage_card(args: argparse.Namespace) -> None:
    """Write ``weights/MODEL_CARD.md`` from the recorded outputs of the other stages (no typed numbers)."""
    pre = json.loads((RUNS / "pretrain" / "metrics.json").read_text())
    stage2 = _last_metrics(RUNS / "graspsam" / "logs" / "metrics.csv")
    stage2b = _last_metrics(_bundled_run() / "logs" / "metrics.csv")

    def _run_text(m: dict[str, str], what: str) -> str:
        if not m:  # a run of an earlier checkout: its log is not here
            return f"{what} (its training log is not in this checkout: `docs/default_model.md`, \"As run\")"
        return (f"{what}: {int(m['epoch']) + 1} epochs, {int(m['step']) + 1} optimiser steps of batch 8, "
                f"final val/loss {float(m['val/loss']):.4f}")
    table = (RUNS / "eval" / "results.md").read_text().strip()
    paired_file = RUNS / "eval" / "paired.md"
    paired_text = ("Paired on the same samples and attempts (`graspsam compare`): per test set, how many "
                   "only GraspSAM's row got right / how many only the baseline's did, and the exact "
                   "McNemar p-value (sim eval: the sets of scenarios pooled, openings as predicted). A "
                   "difference with p above 0.05 is within noise.\n\n"
                   + paired_file.read_text().strip()) if paired_file.is_file() else ""
    results = json.loads((RUNS / "eval" / "results.json").read_text())
    header = json.loads((WEIGHTS / "config.json").read_text())
    data = _data_config()
    size_mb = (WEIGHTS / f"{BUNDLE_NAME}.safetensors").stat().st_size / 1e6
    adapter = header["config"]["adapter"]
    adapter_name = {"rein": "Rein", "lora": "LoRA"}.get(adapter, adapter)
    parts = "grasp decoder" if adapter == "none" else f"{adapter_name} adapter + grasp decoder"
    sets = {name: {**data["sets"].get(spec.get("manifest", name), {}), **spec}  # a prefix set: its source's
            for name, spec in data["sets"].items()}
    def _look(spec: dict[str, Any]) -> str:
        trains = spec["out"].startswith("data_sim/train_")
        look = spec.get("appearance") or (data["train_appearance"] if trains else "plain")
        return f"`{Path(look).name}`" if look.endswith(".yaml") else look

    data_rows = "\n".join(
        f"| `{name}` | {spec['kind']} | {spec['split']} | {spec['seed']} | {spec['scenes']} | "
        f"{spec['candidates']} | {_look(spec)} |"
        for name, spec in sets.items()
    )
    clearance = results.get("sim_eval_clearance") or {}
    clearance_cm = 100 * float(results.get("sim_clearance_m") or 0.0)
    seeds = results["sim_seeds"]
    from graspsam.sim.evaluate import FAILURE_MODES

    sim_rows = "\n".join(
        f"| {row} | {_physical_cell(r)} | {r['attempts']} | {_pct(r['base'])} | {_pct(r['new'])} | "
        f"{_physical_cell(clearance.get(row))} |"
        for row, r in results["sim_eval"].items()
    )
    modes_rows = "\n".join(
        f"| {row} | " + " | ".join(str(r["failure_modes"].get(m, 0)) for m in FAILURE_MODES) + " |"
        for row, r in results["sim_eval"].items()
    )
    fit_samples = pre.get("train_samples_during_fit", pre["train_samples"])
    real_section = real_card_section(_eval_config())
    pre_cfg = yaml.safe_load((CONFIGS / "pretrain.yaml").read_text())
    stopped = ("stopped by the wall-clock cap" if pre_cfg.get("max_steps")
               and pre["global_step"] < pre_cfg["max_steps"] else "the full schedule")
    def _mask_cell(r: dict[str, Any]) -> str:
        ious = [f"{v:.2f}" for v in r.get("mean_mask_iou", {}).values() if v is not None]
        return " / ".join(ious) or "-"

    mask_rows = "\n".join(
        f"| {row} | " + " | ".join(f"{_mask_cell(r)} | {sum(r['wrong_object'].values())} of "
                                    f"{sum(r['samples'].values())}" for r in per_set.values()) + " |"
        for row, per_set in results["grasp_success"].items() if "oracle" not in row
    )
    set_names = list(_eval_config()["test_sets"])
    mask_head = ("| model | " + " | ".join(f"{t} mask IoU (Base / New) | {t} wrong object" for t in set_names)
                 + " |\n|" + "---|" * (1 + 2 * len(set_names)))
    cfg = _eval_config()
    lean = {key: _near_horizontal([f for _, margin, f in _sim_runs(cfg, key) if margin == 0.0])
            for key in ("graspsam", "oracle")}
    lean_text = (f"{lean['graspsam']} of GraspSAM's executed sim eval grasps lie within 30 deg of "
                 f"horizontal, against {lean['oracle']} of the oracle's (trial-verified) ones")
    trainers = {name: yaml.safe_load((CONFIGS / f"{name}.yaml").read_text())["trainer"]
                for name in ("graspsam", *BASELINES)}
    epochs = {name: t["epochs"] for name, t in trainers.items()}
    precisions = {name: str(t.get("precision", "32")) for name, t in trainers.items()}
    precision_names = {"32": "float32", "32-true": "float32", "bf16-mixed": "bfloat16 mixed precision"}
    if len(set(precisions.values())) == 1:
        precision = f"all three in {precision_names.get(precisions['graspsam'], precisions['graspsam'])}"
    else:
        precision = ", ".join(f"{name} {precision_names.get(p, p)}" for name, p in precisions.items())
    caps = {name: t.get("max_minutes") for name, t in trainers.items()}
    steps = {name: _last_metrics(RUNS / name / "logs" / "metrics.csv").get("step") for name in trainers}
    steps_text = ", ".join(f"{LABELS[name]} {int(steps[name]) + 1}" for name in trainers
                           if steps[name] is not None)
    continued = {b: _last_metrics(_continued_run(f"{b}_finetune.yaml") / "logs" / "metrics.csv").get("step")
                 for b in BASELINES if (CONFIGS / f"{b}_finetune.yaml").is_file()}
    if continued and all(v is not None for v in continued.values()):
        cont_text = ", ".join(f"{LABELS[b]} {int(v) + 1}" for b, v in continued.items())
        budget = (f"the wall-clock budget of GraspSAM's stage 2 and then of its stage 2b instead of their "
                  f"steps, one thread each beside other runs: each baseline trained (optimiser steps "
                  f"{steps_text}), then continued on the same sets (`<baseline>_finetune.yaml`, steps "
                  f"{cont_text}); see `docs/default_model.md`")
    elif any(caps[b] for b in BASELINES):
        budget = (f"the wall-clock budget of GraspSAM's stage 2 instead of its steps, at most "
                  f"{max(c for c in caps.values() if c):g} min of one thread each beside a stage-2 run, "
                  f"while GraspSAM's stage 2b adds ~10 min they do not get; optimiser steps {steps_text}; "
                  f"see `docs/default_model.md`")
    elif len(set(epochs.values())) == 1:
        budget = f"the same {epochs['graspsam']} epochs as GraspSAM"
    else:
        budget = (" and ".join(f"{epochs[b]}" for b in BASELINES) + f" epochs against GraspSAM's "
                  f"{epochs['graspsam']}, see `docs/default_model.md`")
    rows = results["grasp_success"]
    ours = rows.get(ROWS["graspsam"], {})
    others = [rows[ROWS[b]] for b in BASELINES if ROWS[b] in rows]  # the detectors, not reranked rows
    ahead = {t: all(ours[t]["h"] > o[t]["h"] for o in others) for t in ours}
    phys = results["sim_eval"].get(ROWS["graspsam"], {}).get("success_rate") or 0.0
    reranked = results["sim_eval"].get(ROWS["graspsam_rerank"], {}).get("success_rate")
    reranked_modes = results["sim_eval"].get(ROWS["graspsam_rerank"], {}).get("failure_modes") or {}
    worst_mode = max(reranked_modes, key=reranked_modes.get) if reranked_modes else "n/a"
    reranked_misses = (f"its most common failure is `{worst_mode}` ({reranked_modes[worst_mode]} of "
                       f"{sum(reranked_modes.values())} failed attempts)" if reranked_modes else "")
    goals = "; ".join(
        [f"ahead of every baseline on {t} H: {'yes' if ok else 'no'}" for t, ok in ahead.items()]
        + [f"physical success >= 86 % (the paper's robot): {'yes' if phys >= 0.86 else 'no'} "
           f"({100 * phys:.1f} %, the top grasp)"]
        + ([f"with the outcome reranker: {'yes' if reranked >= 0.86 else 'no'} ({100 * reranked:.1f} % on "
            f"these scenarios; `docs/default_model.md` gives further sets)"]
           if reranked is not None else [])
    )
    outcome_text = _outcome_text()
    detectors = [d for d in ("graspsam", *BASELINES) if ROWS[f"{d}_rerank"] in rows and ROWS[d] in rows]
    if detectors and outcome_text:
        lower = [t for t in ours if all(rows[ROWS[f"{d}_rerank"]][t]["h"] < rows[ROWS[d]][t]["h"]
                                        for d in detectors)]
        sim = results["sim_eval"]
        lifts_more = all(sim.get(ROWS[f"{d}_rerank"], {}).get("success_rate", 0.0)
                         > sim.get(ROWS[d], {}).get("success_rate", 1.0) for d in detectors)
        named = " and ".join(filter(None, [", ".join(lower[:-1]), lower[-1]])) if lower else ""
        verdict = (f"lower than their detectors' on the {named} H" if lower
                   else "not lower than their detectors' on every test set")
        outcome_text += "\n\n" + textwrap.fill(
            f"On the rectangle metric the reranked rows score {verdict}"
            + (", while every one lifts more in the simulator: the labelled rectangles are the few "
               "candidates the annotator tried, and the reranker often picks another grasp "
               "(`docs/default_model.md`)." if lifts_more else "."),
            width=104, break_on_hyphens=False)
    sim_attempts = next(iter(results["sim_eval"].values()), {}).get("attempts", "?")
    seeds_text = " and ".join(str(x) for x in seeds)
    miou = ", ".join(f"{k} {v:.3f}" for k, v in pre["val_miou"].items())
    restored = ("\n  (The stage's record was restored after it was lost; the mIoU re-measured on the same"
                "\n  weights, `docs/default_model.md`.)" if pre.get("restored") else "")
    text = f"""# Model card: graspsam_default

The GraspSAM model bundled with the `graspsam` package (`{BUNDLE_NAME}.safetensors`, {size_mb:.1f} MB,
float32, self-contained: frozen SAM + {parts}; config in `config.json`). Built by
`scripts/default_model.py` from `configs/default_model/*.yaml`; details in `docs/default_model.md`.

## Model

* SAM backbone `{pre['backbone']}` (MobileSAM family, TinyViT 32/64/96/128) at {pre['img_size']} px,
  trained by us from random initialisation (stage 1, promptable segmentation).
* GraspSAM `{header['config']['name']}`: adapter `{header['config']['adapter']}`, SAM frozen; {parts}
  trained in stage 2. `width_scale` {header['config']['width_scale']}.

## Data

Simulated only: Bullet scenes of `pybullet_data`'s procedural `random_urdfs` objects, 256 px, grasp
rectangles from simulated parallel-jaw trials (`graspsam sim annotate`, kept as the committed
manifests `configs/default_model/manifests/`, then `graspsam sim render`).

| set | kind | objects | seed | scenes | candidate grasps per object | appearance |
|---|---|---|---|---|---|---|
{data_rows}

A set with an appearance file is another rendering of its manifest's scenes and trials
(`graspsam sim render --appearance`, render seed {data['train_render_seed']}): the same objects,
poses and labels, randomised colours, textures, light and sensor, the camera backed off (`docs/sim.md`).

`test_clutter_dense` holds the same scenes, images and objects as `test_clutter` (same seed), each
object given 24 candidate grasps to try instead of 8, so more of its good grasps are labelled (and
objects whose 8 candidates gave no positive are in it too).

## Training (seed 0)

* Stage 1 (SAM segmentation): {fit_samples} training samples, {pre['global_step']} optimiser steps of
  batch 8 (~{pre['global_step'] / -(-fit_samples // 8):.1f} epochs; {stopped}, {pre['minutes']} min),
  then BatchNorm recalibration; validation mIoU of the mask at input resolution
  ({pre['val_samples']} samples, per prompt): {miou}.{restored}
* {_run_text(stage2, "Stage 2 (GraspSAM, SAM frozen; plain renders, `graspsam.yaml`)")}.
* {_run_text(stage2b, "Stage 2b (stage 2 continued on the plain and the far, randomised renders, "
                      "`finetune.yaml`)")}.
* Precision of stage 2 and the baselines' training (`trainer.precision`):
  {precision}; the weights are kept and shipped in float32.

## Results (held-out simulated scenes)

Grasp success rate, top-1, 10 positive clicks on the ground-truth mask (IoU > 0.25 and angle < 30 deg
against any ground-truth rectangle, prompt seed 0), through the `graspsam eval` engine; physical
success through `graspsam sim eval` (6 cluttered objects from a 20-object set, 10 clicks, top grasp
executed with its pose on a 0.1 mm / 1e-4 rad grid, lift 20 cm, wrong object = failure) on
{len(seeds)} sets of {cfg['sim_scenes']} scenarios
(`--seed` {seeds_text}): the pooled rate, its 95 % (Wilson) interval, then each set's count.
Baselines: two-stage GG-CNN / GR-ConvNet trained on the same data, batch size, targets and
augmentation ({budget}), segmenting with the stage-1 SAM. n = samples.

{table}

{paired_text}

| sim eval | success [95 % interval] (per set) | attempts | Base objects | New objects | \
success, openings +{clearance_cm:g} cm |
|---|---|---|---|---|---|
{sim_rows}

The last column is a second run of the same scenes with {clearance_cm:g} cm added to every predicted
opening before execution (`graspsam sim eval --opening-margin`, a robot's pre-grasp clearance); the
other columns execute the openings as predicted, the protocol's default.

{outcome_text}

Failed attempts by what the simulated trial recorded (`failure_modes` of the sim eval report; openings
as predicted): `slipped`, the target was between both fingers once they closed but did not rise;
`approach_blocked`, a finger came down on something before reaching the grasp depth and the target
was not gripped; `missed`, the fingers closed without the target between them; `wrong_object`,
another object rose; `dropped`, the target rose but was no longer held; `no_grasp`, nothing to
execute (the oracle: no verified grasp among its candidates); `invalid_grasp`, a centre off the
image or the depth.

| model | {" | ".join(FAILURE_MODES)} |
|---|{"---|" * len(FAILURE_MODES)}
{modes_rows}

Masks (a diagnostic; the rectangle metric does not use them): mean IoU of the predicted mask with the
prompted object's, and the predictions whose mask has IoU < 0.5 with it ("wrong object"). The
two-stage baselines' masks are the stage-1 SAM's; the reranked rows' are their detector's, cut where the
depth jumps. sim eval renders at {_eval_config()['sim_image_size']} px, the training resolution.

{mask_head}
{mask_rows}

Goals: {goals}.
{real_section}
## Limitations

* Trained on simulation only, on a CPU budget of about an hour per stage on 2 cores: small data, a
  small SAM at 256 px that never saw a real image. The far, randomised training renders narrow the
  gap to photographs but do not close it (the real validation scenes above, with their few
  samples). For real images, train on Jacquard / Grasp-Anything from the official SAM checkpoints
  with `graspsam train` (`configs/graspsam_paper.yaml`).
* Objects are small at 256 px (2-3 % of the image) and the grasp maps are 64 x 64: thin objects and
  parts narrower than ~8 px are where masks and grasps fail first.
* Physical success in clutter (sim eval, {100 * phys:.0f} % pooled for the top grasp) is below the
  paper's robot (86 %);
  the failure table above says how its attempts failed. Angles: {lean_text}. The grasp features
  come from a 16 x 16 SAM embedding at this resolution; a finer S/4 encoder feature in the decoder
  (an experiment, not kept) gave better masks and single-object grasps but not better clutter or
  physical results (`docs/default_model_experiments.md`); neither did three times the trials per
  cluttered training object, and twice the cluttered training scenes (900, the recipe's since 2026-12-14)
  raised grasp success on every test set for two training seeds but not the physical
  count. The annotator's grasp sampler given the target's true mask and a collision
  check on the rendered height map, with no model and no trial, also stays below 86 % on the same
  attempts (`benchmarks/sim_grasp_choice.py`). The outcome reranker, a model of the trial's outcome
  on GraspSAM's mask cut where the depth jumps, lifts {_pct(reranked)} % (it needs a metric depth image
  and the camera intrinsics); {reranked_misses} (`docs/default_model.md`).
* Grasp success in clutter depends on how densely the test objects are labelled: with 8 candidate
  grasps tried per object (`clutter`) a grasp on a part of the object no trial covered counts as a
  miss, for every model; `clutter_dense` judges the same scenes against 24 candidates per object.
  The rectangle metric is a proxy either way; sim eval executes the grasp.
* Deviations from the paper: our own SAM instead of SA-1B weights; lr 1e-3 instead of 1e-5; the
  official code's Dice + BCE mask loss instead of MSE; few epochs; angle and width supervised on the
  ground-truth grasp pixels only, the narrowest grasp kept where rectangles overlap, seeded dihedral
  augmentation, the width term of the grasp loss weighted 10 and too-narrow openings counted 4x in
  it (see `docs/default_model.md`).
* The stage-2 variants (target options, width weight, epochs, object zoom, the width expectile's
  weight) were compared on the seed-0 sim eval scenarios, so GraspSAM's seed-0 count is optimistic.
  Until the width-expectile variants (2026-12-14) no variant had been run on the seed-1 scenarios
  before a choice; those variants were, although the choice among them followed seed 0 and grasp success
  (`docs/default_model.md`), so the seed-1 count is no longer strictly unseen. The adapter choice
  (Rein against none and LoRA) followed the validation split and the grasp success on
  the enlarged test sets, so GraspSAM's grasp success is optimistic too.
* The test sets are a few hundred samples (n above; sim eval {sim_attempts} attempts per model): a
  difference of a point or two in grasp success, or of a few attempts, is within noise.
"""
    (WEIGHTS / "MODEL_CARD.md").write_text(text)
    print(text)


STAGES = {
    "annotate": stage_annotate,
    "data": stage_data,
    "pretrain": stage_pretrain,
    "train": stage_train,
    "finetune": stage_finetune,
    "outcome": stage_outcome,
    "baselines": stage_baselines,
    "eval": stage_eval,
    "real": stage_real,
    "bundle": stage_bundle,
    "card": stage_card,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("stage", choices=list(STAGES))
    parser.add_argument("overrides", nargs="*", help="key=value overrides for train / baselines")
    parser.add_argument("--dry-run", action="store_true", help="print the commands only")
    parser.add_argument("--workers", type=int, default=None, help="annotate / data: parallel workers")
    parser.add_argument("--appearance", default=None,
                        help="data: appearance of the training renders (preset or YAML; default data.yaml's)")
    parser.add_argument("--skip-sim", action="store_true", help="eval: grasp success only, no sim eval")
    parser.add_argument("--models", default=None, help="eval: comma-separated subset of " + ",".join(ROWS))
    parser.add_argument("--reuse", action="store_true",
                        help="eval: keep finished reports (deterministic for a seed) instead of rerunning")
    args = parser.parse_args(argv)
    STAGES[args.stage](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
