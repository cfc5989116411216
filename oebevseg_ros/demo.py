"""`oebevseg demo` (what `make demo` runs): the whole path on a world the demo checkpoint never
saw, through the real node.

1. a synthetic nuScenes-format world of held-out scenes (its own seed), checked with the devkit;
2. converted to MCAP bags (`oebevseg convert`);
3. the committed checkpoint loaded (its configs printed);
4. `bev_node` started as a ROS 2 process, the bags replayed into it by `oebevseg replay` (another
   process), its /bev outputs and /diagnostics recorded into an MCAP bag
   (``oebevseg_ros.live_run``);
5. the recorded grids and vehicles scored against the bags' ground truth with the metrics,
   and compared, keyframe by keyframe, with `oebevseg eval-bag` on the same bags and
   checkpoint (the published grid's cells above 50 are exactly the metric's decision, so the
   two must agree cell for cell, and the boxes box for box); the IoU and instance tables and
   PNGs (cameras, prediction and boxes vs truth, center heatmap);
6. everything shut down (the node must exit 0) and where each output is printed.

With ``--backend onnxruntime`` the checkpoint is first exported (`oebevseg export`) and the
node and eval-bag both run the ONNX model; eval-bag then also runs the checkpoint with
PyTorch, and the two backends must agree on every keyframe: probabilities within
BACKEND_TOLERANCE, and the same occupied cells except where PyTorch's probability lies within
it of 0.5 (those are counted).

The ROS processes run on their own domain, discovery limited to this host, so the demo never
publishes into a graph the user has running.
"""

from __future__ import annotations

import contextlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from live_runtime.topics import (
    GT_TOPIC,
    OUTPUTS_OF_NODE,
)
from msg_adapters.grid import occupied_cells
from msg_adapters.msg_types import T_DIAGNOSTIC_ARRAY, T_FLOAT64
from msg_adapters.outputs import OUTPUTS
from oebevseg_core.deploy.agreement import BACKEND_TOLERANCE, backend_agreement
from oebevseg_ros.demo_bags import camera_images, read_ground_truth, read_live, same_boxes
from oebevseg_ros.live_run import LiveRunError, forget_unmarked_recording, run_live
from oebevseg_ros.package_files import DEMO_CHECKPOINT

RECORDED = {OUTPUTS_OF_NODE[name]: t for name, t in OUTPUTS.items()} | {
            "/diagnostics": T_DIAGNOSTIC_ARRAY,
            "/bev_node/debug/processing_time_ms": T_FLOAT64,
            "/bev_node/debug/pipeline_latency_ms": T_FLOAT64}


# What eval-bag writes into its output bag (an earlier demo's, unmarked, is replaced).
EVAL_BAG_TOPICS = {*OUTPUTS_OF_NODE.values(), GT_TOPIC}

# What the demo writes under --out (sample.png: what an earlier `make demo` drew); anything else
# there makes it refuse the directory, so it never replaces a user's data.
DEMO_ENTRIES = {"nuscenes", "bags", "live", "eval_bag", "eval_bag_pytorch", "pictures",
                "results.json", "bev_node.log", "replay.log", "sample.png", "model.onnx"}


class DemoError(RuntimeError):
    """A stage that failed; the message says which and why."""


@dataclass
class DemoOptions:
    out: Path = Path("out/demo")
    checkpoint: Path = DEMO_CHECKPOINT
    scenes: int = 4
    samples_per_scene: int = 10
    seed: int = 0  # the demo checkpoint trained on seed 101 (models/README.md)
    image_size: tuple[int, int] = (1600, 900)
    rate: float = 0.5  # replay speed: keyframes at 1 Hz, within the node's ~1.6 Hz here
    pictures: int = 4
    domain_id: int | None = None  # None: one of our own, from the process id
    progress: bool = True
    backend: str = "auto"  # onnxruntime: export the checkpoint and run the ONNX model


@dataclass
class DemoResult:
    table: str = ""
    keyframes: int = 0  # ground-truth keyframes in the bags
    scored: int = 0  # keyframes the node published, scored
    dropped: int = 0  # keyframes it did not publish
    equal_to_eval_bag: bool = False
    differing_cells: int = 0
    objects_equal_to_eval_bag: bool = False
    differing_object_frames: int = 0  # published keyframes whose boxes differ from eval-bag's
    node_exit: int | None = None
    node_counters: dict = field(default_factory=dict)
    backends: dict | None = None  # onnxruntime against PyTorch (``_compare_backends``)
    paths: dict = field(default_factory=dict)


class _Stages:
    def __init__(self, total: int, log) -> None:
        self.total, self.n, self.log, self.t0 = total, 0, log, time.perf_counter()

    def __call__(self, what: str) -> None:
        self.n += 1
        self.log(f"\n[{self.n}/{self.total}] {what}  ({time.perf_counter() - self.t0:.0f} s)")


def _world(opts: DemoOptions, stage, log) -> Path:
    from oebevseg_core.data.check import check_dataset
    from oebevseg_core.synth.config import SynthConfig
    from oebevseg_core.synth.generate import MARKER, generate, is_synthetic_world

    w, h = opts.image_size
    cfg = SynthConfig(scenes=opts.scenes, samples_per_scene=opts.samples_per_scene,
                      seed=opts.seed, image_width=w, image_height=h)
    root = opts.out / "nuscenes"
    stage(f"synthetic world: {opts.scenes} scenes x {opts.samples_per_scene} keyframes at "
          f"{w}x{h}, seed {opts.seed} (held out: the demo checkpoint trained on seed 101)")
    same = False
    if is_synthetic_world(root):
        with contextlib.suppress(ValueError, OSError):
            had = json.loads((root / MARKER).read_text())
            same = {k: v for k, v in had.items() if k != "workers"} == {
                k: v for k, v in cfg.__dict__.items() if k != "workers"}
    if same:
        log(f"  {root} holds this world already (same config and seed: same bytes); kept")
    else:
        generate(cfg, root, force=True, progress=opts.progress)
        log(f"  wrote {root}")
    report = check_dataset(root, cfg.version, samples=1)
    if not report.ok:
        raise DemoError(f"the world at {root} does not check:\n{report.summary()}")
    log("  nuscenes-devkit loads it; every table link, chain, pose and file checks")
    return root


def _bags(opts: DemoOptions, world: Path, stage, log) -> list[Path]:
    from bags.convert import convert

    stage("converting to rosbag2 MCAP bags (oebevseg convert)")
    out = opts.out / "bags"
    reports = convert(world, "v1.0-mini", out, force=True, progress=opts.progress)
    bags = [Path(r.bag) for r in reports]
    log(f"  {len(bags)} bags in {out}: " + ", ".join(b.name for b in bags))
    return bags


def _checkpoint(opts: DemoOptions, stage, log) -> dict:
    """The checkpoint's configs; with the onnxruntime backend, its export (``model``: the file
    the node and eval-bag run)."""
    from oebevseg_core.deploy.backends import read_metadata
    from oebevseg_core.engine.checkpoint import load_checkpoint

    backend, export = _plan(opts)
    if backend == "onnxruntime" and not export:
        stage(f"exported model {opts.checkpoint} (no checkpoint to compare PyTorch with)")
        cfg, _, scan = read_metadata(opts.checkpoint)
        log(f"  modality {cfg.modality}, input {cfg.image_hw[0]}x{cfg.image_hw[1]}, scan {scan}")
        return {"modality": cfg.modality, "grid": cfg.grid, "model": Path(opts.checkpoint),
                "pytorch_checkpoint": None}
    stage(f"checkpoint {opts.checkpoint}" + (", exported to ONNX" if backend == "onnxruntime"
                                             else ""))
    model, extra = load_checkpoint(opts.checkpoint, map_location="cpu")
    cfg = model.cfg
    n = sum(p.numel() for p in model.parameters())
    train = extra.get("train_config", {})
    log(f"  modality {cfg.modality}, input {cfg.image_hw[0]}x{cfg.image_hw[1]}, "
        f"{n / 1e6:.2f} M parameters; {extra.get('step', '?')} steps of `oebevseg train` on "
        f"{train.get('dataroot', '?')} (command and seed: "
        f"{Path(opts.checkpoint).parent / 'README.md'})")
    if backend != "onnxruntime":
        return {"modality": cfg.modality, "grid": cfg.grid, "model": Path(opts.checkpoint),
                "pytorch_checkpoint": None}
    from oebevseg_core.deploy.onnx_export import export_onnx

    report = export_onnx(model, opts.out / "model.onnx", extra=extra)
    log(f"  exported to {report.path} ({report.bytes / 2**20:.1f} MiB, {report.nodes} ONNX "
        f"nodes) in {report.seconds:.0f} s; the node and eval-bag run it with onnxruntime")
    return {"modality": cfg.modality, "grid": cfg.grid, "model": report.path,
            "pytorch_checkpoint": Path(opts.checkpoint)}


def _live(opts: DemoOptions, model: Path, bags: list[Path], keyframes: int, stage, log,
          result: DemoResult) -> Path:
    """Node + replay + recorder (``oebevseg_ros.live_run``); returns the recorded bag."""
    stage(f"live: bev_node as a ROS 2 process, the bags replayed into it at {opts.rate:g}x, "
          "its outputs recorded")
    try:
        live, result.node_exit = run_live(
            bags, model, opts.out, RECORDED, rate=opts.rate,
            domain_id=opts.domain_id, expected_grids=keyframes, progress=opts.progress,
            log=log)
    except LiveRunError as e:
        raise DemoError(str(e)) from None
    return live


def clear_pictures(pics: Path) -> None:
    """Remove an earlier run's pictures: PNG files only, or the folder is not ours to empty."""
    if not pics.exists():
        return
    old = list(pics.iterdir()) if pics.is_dir() else [pics]
    if not pics.is_dir() or any(not (f.is_file() and f.suffix == ".png") for f in old):
        raise DemoError(f"{pics} holds something other than the demo's pictures; move it")
    for f in old:
        f.unlink()


@dataclass
class _Recorded:
    """The recorded live outputs beside the bags' truth and eval-bag's predictions."""

    gt: dict  # stamp -> (bag, vehicle, visibility)
    gt_objects: dict  # stamp -> (true boxes, true instance map)
    grids: dict  # stamp -> the published grid's cell values
    heat: dict  # stamp -> the published centre heatmap
    live_boxes: dict  # stamp -> the published vehicles
    scored: list[int]  # the keyframe stamps the node published
    preds: dict = field(default_factory=dict)  # stamp -> eval-bag's prediction
    rows: dict = field(default_factory=dict)  # table row -> Scores


def _score(opts: DemoOptions, model: Path, bags: list[Path], live: Path, grid, stage,
           result: DemoResult) -> _Recorded:
    """The recorded grids and vehicles scored against the truth, and eval-bag on the same
    bags scored beside them; how far the two differ goes into ``result``."""
    from bags.eval_bag import evaluate_bags
    from oebevseg_core.engine.evaluate import Scores
    from oebevseg_core.engine.metric import predicted_cells
    from oebevseg_core.instances import Vehicle

    stage("scoring the recorded outputs against the bags' ground truth, beside eval-bag")
    gt, gt_objects = read_ground_truth(bags, grid)
    grids, heat, diag, live_boxes = read_live(live)
    rec = _Recorded(gt, gt_objects, grids, heat, live_boxes, sorted(s for s in grids if s in gt))
    result.keyframes, result.scored = len(gt), len(rec.scored)
    result.dropped = len(gt) - len(rec.scored)
    result.node_counters = {k: v for k, v in diag.items() if k.startswith(
        ("sets superseded", "sync drops", "errors", "frames published", "latency"))}
    if not rec.scored:
        raise DemoError(f"the node published no grid at a keyframe stamp ({len(grids)} grids "
                        f"recorded in {live}); see {opts.out / 'bev_node.log'}")
    forget_unmarked_recording(opts.out / "eval_bag", EVAL_BAG_TOPICS)
    ev, _ = evaluate_bags(model, bags, opts.out / "eval_bag", device="cpu",
                          force=True, keep_predictions=True, progress=opts.progress)
    rec.preds = {stamp: p for (_, stamp), p in ev.predictions.items()}
    objects = {stamp: v for (_, stamp), v in ev.objects.items()}
    live_counts, same_counts = Scores.empty(grid), Scores.empty(grid)
    differing = differing_frames = 0
    for s in rec.scored:
        _, vehicle, vis = gt[s]
        cells = occupied_cells(grids[s])
        live_counts.iou.update(cells, vehicle, vis)
        mine = live_boxes.get(s, [])
        if s in gt_objects:  # the recorded boxes: detection only (no instance map published)
            boxes, true_map = gt_objects[s]
            found = [Vehicle(x, y, yaw, length, width, score, 0, (0, 0))
                     for x, y, yaw, length, width, score in mine]
            live_counts.instances.update(found, None, boxes, true_map, vis)
        if s in rec.preds:
            theirs = predicted_cells(rec.preds[s].vehicle_prob)
            same_counts.iou.update(theirs, vehicle, vis)
            if s in gt_objects:
                same_counts.add_instances(rec.preds[s], *gt_objects[s], vis)
            differing += int((theirs != cells).sum())
            differing_frames += not same_boxes(mine, objects[s])
        else:
            differing += cells.size  # eval-bag could not score what the node published
            differing_frames += 1
    result.differing_cells = differing
    result.differing_object_frames = differing_frames
    # Equal cells on every keyframe (one eval-bag did not score counts all its cells) imply
    # equal integer counts.
    result.equal_to_eval_bag = differing == 0
    result.objects_equal_to_eval_bag = differing_frames == 0
    rec.rows = {"bev_node (recorded live)": live_counts, "eval-bag, same keyframes": same_counts}
    if result.dropped:
        rec.rows["eval-bag, every keyframe"] = Scores(ev.counts, ev.instances)
    return rec


def _say_scores(rec: _Recorded, result: DemoResult, log) -> None:
    """The tables and whether live equals eval-bag, as the demo prints them."""
    from oebevseg_core.engine.evaluate import format_tables

    result.table = format_tables(rec.rows, "center")
    log(result.table)
    log("  (the node publishes boxes, not instance masks: its PQ is eval-bag's, same keyframes)")
    log(f"  the node published {result.scored} of {result.keyframes} keyframes"
        + (f" ({result.dropped} dropped)" if result.dropped else " (none dropped)"))
    log("  live = eval-bag: " + ("the same cells on every published keyframe, so the same "
                                 "integer counts" if result.equal_to_eval_bag else
                                 f"NO, {result.differing_cells} cells differ"))
    log("  live = eval-bag, vehicles: " + (
        "the same boxes on every published keyframe" if result.objects_equal_to_eval_bag
        else f"NO, {result.differing_object_frames} keyframes' boxes differ"))
    for k, v in result.node_counters.items():
        log(f"  node: {k} = {v}")


def _pictures(opts: DemoOptions, rec: _Recorded, grid, log) -> Path:
    """PNGs of a few published keyframes: cameras, the published grid and heatmap, the
    published boxes against the true ones."""
    from oebevseg_core.engine.pictures import prediction_sheet
    from oebevseg_core.util.files import write_png

    pics = opts.out / "pictures"
    clear_pictures(pics)
    scored = rec.scored
    chosen = [scored[int(i)] for i in np.unique(np.linspace(
        0, len(scored) - 1, min(opts.pictures, len(scored))).round().astype(int))]
    written = []
    for s in chosen:
        bag, _, vis = rec.gt[s]
        values = rec.grids[s]
        prob = np.where(values >= 0, values, 0).astype(np.float32) / 100
        center = rec.heat.get(s, np.zeros_like(prob))
        true_boxes = [(b.center[0], b.center[1], b.yaw, b.size[1], b.size[0])
                      for b in rec.gt_objects.get(s, ([], None))[0]]
        sheet = prediction_sheet(camera_images(Path(bag), s), prob, center, grid, vis,
                                 title=f"{Path(bag).name} @ {s} ns: bev_node output as "
                                       "recorded", what="published grid / 100",
                                 predicted_boxes=[b[:5] for b in rec.live_boxes.get(s, [])],
                                 true_boxes=true_boxes)
        written.append(write_png(pics / f"{Path(bag).name}_{s}.png", sheet))
    log(f"  {len(written)} pictures in {pics}")
    return pics


def _write_results(opts: DemoOptions, rec: _Recorded, model: Path, bags: list[Path],
                   result: DemoResult) -> Path:
    """results.json, once: the tables, live against eval-bag, the node's counters and, with
    the onnxruntime backend, its agreement with PyTorch."""
    from oebevseg_core.engine.evaluate import results_json
    from oebevseg_core.util.files import write_text_atomic

    extra = {} if result.backends is None else {"backends": result.backends}
    path = opts.out / "results.json"
    write_text_atomic(path, results_json(
        rec.rows, "center", bags=[str(b) for b in bags], checkpoint=str(model),
        keyframes=result.keyframes, published=result.scored, dropped=result.dropped,
        live_equals_eval_bag=result.equal_to_eval_bag, differing_cells=result.differing_cells,
        live_objects_equal_eval_bag=result.objects_equal_to_eval_bag,
        differing_object_frames=result.differing_object_frames, node=result.node_counters,
        **extra))
    return path


def _plan(opts: DemoOptions) -> tuple[str, bool]:
    """(the backend the node runs, whether the checkpoint is exported for it first): an .onnx
    model runs on onnxruntime; a checkpoint with ``--backend onnxruntime`` is exported."""
    from oebevseg_core.deploy.backends import backend_for

    if opts.backend == "onnxruntime" and Path(opts.checkpoint).suffix.lower() != ".onnx":
        return "onnxruntime", True
    return backend_for(opts.checkpoint, opts.backend), False


def _compare_backends(opts: DemoOptions, checkpoint: Path, bags: list[Path], onnx_preds: dict,
                      stage, log) -> dict:
    """eval-bag with PyTorch on ``checkpoint`` against the onnxruntime predictions, keyframe
    by keyframe (``backend_agreement``)."""
    from bags.eval_bag import evaluate_bags

    stage("the same bags through eval-bag with PyTorch, against onnxruntime")
    forget_unmarked_recording(opts.out / "eval_bag_pytorch", EVAL_BAG_TOPICS)
    ev, _ = evaluate_bags(checkpoint, bags, opts.out / "eval_bag_pytorch", device="cpu",
                          force=True, keep_predictions=True, progress=opts.progress)
    torch_preds = {stamp: p for (_, stamp), p in ev.predictions.items()}
    report = backend_agreement(torch_preds, onnx_preds)
    log(f"  {report['keyframes']} keyframes; largest probability difference "
        f"{report['max_prob_diff']:.2e} (vehicle) and {report['max_center_diff']:.2e} (center), "
        f"tolerance {BACKEND_TOLERANCE:g}")
    log(f"  occupied cells that differ: {report['differing_cells']}, of which "
        f"{report['differing_near_half']} where PyTorch's probability is within "
        f"{BACKEND_TOLERANCE:g} of 0.5 (such cells: {report['cells_near_half']})")
    log("  onnxruntime = PyTorch: " + ("yes, within the tolerance on every keyframe"
                                       if report["agree"] else "NO"))
    return report


def run_demo(opts: DemoOptions, log=print) -> DemoResult:
    from oebevseg_core.util.interrupt import signals_raise
    from oebevseg_core.util.safety import check_output_path

    opts.out = check_output_path(opts.out)
    if not Path(opts.checkpoint).is_file():
        raise DemoError(f"checkpoint {opts.checkpoint} does not exist")
    if not (opts.rate > 0 and np.isfinite(opts.rate)):
        raise ValueError(f"--rate must be a positive number, got {opts.rate}")
    if opts.out.is_dir():
        foreign = sorted(p.name for p in opts.out.iterdir() if p.name not in DEMO_ENTRIES
                         and not p.name.startswith(".partial-"))
        if foreign:
            raise DemoError(f"--out {opts.out} holds {foreign[:5]}, which the demo did not "
                            "write; name a new directory (the demo replaces what it wrote "
                            "there on every run)")
    opts.out.mkdir(parents=True, exist_ok=True)
    # An earlier run's results would otherwise outlive a run stopped before it writes its own
    # (results.json is written last, once everything is scored).
    (opts.out / "results.json").unlink(missing_ok=True)
    result = DemoResult()
    stage = _Stages(7 if _plan(opts)[1] else 6, log)
    t0 = time.perf_counter()
    with signals_raise():
        world = _world(opts, stage, log)
        bags = _bags(opts, world, stage, log)
        info = _checkpoint(opts, stage, log)
        keyframes = opts.scenes * opts.samples_per_scene
        live = _live(opts, info["model"], bags, keyframes, stage, log, result)
        recorded = _score(opts, info["model"], bags, live, info["grid"], stage, result)
        _say_scores(recorded, result, log)
        pictures = _pictures(opts, recorded, info["grid"], log)
        if info["pytorch_checkpoint"] is not None:
            result.backends = _compare_backends(opts, info["pytorch_checkpoint"], bags,
                                                recorded.preds, stage, log)
        results = _write_results(opts, recorded, info["model"], bags, result)
    stage("done: everything is shut down")
    result.paths.update(world=world, bags=opts.out / "bags", live=live,
                        node_log=opts.out / "bev_node.log", results=results, pictures=pictures,
                        eval_bag=opts.out / "eval_bag")
    for name, p in result.paths.items():
        log(f"  {name:<10} {p}")
    log(f"demo finished in {time.perf_counter() - t0:.0f} s")
    return result
