"""The instance metrics, beside the IoU: detection AP by BEV centre distance and panoptic
quality of the vehicle class, under the same two protocols.

Detection (nuScenes' detection matching, on BEV centres): within each frame the predicted
vehicles, strongest score first, each take the nearest ground-truth box not yet taken whose
centre lies closer than the threshold (0.5, 1, 2, 4 m). Over the split: precision against
recall at 101 recall points (linear interpolation, zero beyond the last recall), AP the mean
of max(precision - 0.1, 0) / 0.9 over recall above 0.1, mAP the mean over the thresholds.
For the true positives at 2 m, as the devkit takes them (its running mean along the recall
curve, ``true_positive_errors``): the centre distance (m), scale error 1 - IoU of the two
boxes aligned on one centre and heading (on the plane: heights are taken as equal), and
orientation error |yaw difference| modulo pi (rad; cells do not give a vehicle's front, where
the devkit's car error is modulo 2 pi). Equal scores rank as in the devkit (the later
detection first). Ground truth: the boxes whose centre lies on the grid.

Panoptic quality: predicted and true instance masks on the grid match when their IoU exceeds
0.5 (then at most one match each); PQ = SQ x RQ with SQ the matches' mean IoU and RQ = TP /
(TP + FP / 2 + FN / 2).

Protocols: ``unfiltered`` counts every vehicle; ``filtered`` ignores vehicles of visibility
level 1, as the IoU does: such a box is no false negative, a prediction matched to it is
neither true nor false, its cells are void in the panoptic masks, and a predicted instance
lying mostly (more than half) in void cells is no false positive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from oebevseg_core.data.targets import EgoBox
from oebevseg_core.engine.metric import PROTOCOLS
from oebevseg_core.grid import BevGrid
from oebevseg_core.instances import Vehicle

DISTANCES_M = (0.5, 1.0, 2.0, 4.0)
TP_DISTANCE_M = 2.0
MIN_RECALL = MIN_PRECISION = 0.1
RECALL_POINTS = 101


def box_params(box: EgoBox) -> tuple[float, float, float, float, float]:
    """(x, y, yaw, length, width) of a ground-truth box."""
    w, length, _ = box.size
    return float(box.center[0]), float(box.center[1]), float(box.yaw), float(length), float(w)


def yaw_error(a: float, b: float) -> float:
    """|a - b| modulo pi, in [0, pi/2]."""
    d = abs(a - b) % math.pi
    return min(d, math.pi - d)


def aligned_iou(l1: float, w1: float, l2: float, w2: float) -> float:
    """IoU of two boxes on one centre and heading, on the plane (nuScenes' scale error is
    1 - this where the heights are equal; the devkit's ``scale_iou`` takes them too)."""
    inter = min(l1, l2) * min(w1, w2)
    return inter / (l1 * w1 + l2 * w2 - inter)


def devkit_order(scores: np.ndarray) -> np.ndarray:
    """Detections strongest first, equal scores the later one first: the devkit's
    ``sorted((score, index))[::-1]`` (nuscenes/eval/detection/algo.py, ``accumulate``)."""
    return np.lexsort((-np.arange(len(scores)), -np.asarray(scores, dtype=np.float64)))


def _curve(scores: np.ndarray, tp: np.ndarray, n_true: int):
    """(order, hits, precision, recall) of the detections ranked as the devkit ranks them."""
    order = devkit_order(scores)
    hits = tp[order].astype(np.float64)
    tps, fps = np.cumsum(hits), np.cumsum(1.0 - hits)
    return order, hits, tps / (tps + fps), tps / n_true


def average_precision(scores: np.ndarray, tp: np.ndarray, n_true: int) -> float:
    """nuScenes' AP of detections (``scores``, ``tp`` flags) against ``n_true`` boxes (the
    devkit's ``calc_ap``). NaN without ground truth (the devkit says 0: nothing to find is
    not the same as finding nothing)."""
    if n_true == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    _, _, precision, recall = _curve(scores, tp, n_true)
    at = np.interp(np.linspace(0.0, 1.0, RECALL_POINTS), recall, precision, right=0.0)
    kept = at[int(round(100 * MIN_RECALL)) + 1:] - MIN_PRECISION
    return float(np.clip(kept, 0.0, None).mean() / (1.0 - MIN_PRECISION))


def _cummean(x: np.ndarray) -> np.ndarray:
    """The running mean, NaNs left out (the devkit's ``cummean``)."""
    sums, counts = np.nancumsum(x), np.cumsum(~np.isnan(x))
    return np.divide(sums, counts, out=np.zeros_like(sums), where=counts != 0)


def true_positive_errors(scores: np.ndarray, tp: np.ndarray, errors: np.ndarray,
                         n_true: int) -> np.ndarray:
    """nuScenes' TP errors (the devkit's ``accumulate`` and ``calc_tp``): each error's
    running mean over the true positives, strongest first, taken along the recall curve
    (through the confidence at each of the 101 recall points) and averaged from recall
    0.1 to the highest recall reached. ``errors``: (N, k), one row per detection (only the
    true positives' are read). 1 for each error where no recall above 0.1 is reached (the
    devkit's value); NaN without ground truth."""
    k = errors.shape[1]
    if n_true == 0:
        return np.full(k, np.nan)
    if not tp.any():
        return np.ones(k)
    order, hits, _, recall = _curve(scores, tp, n_true)
    conf = np.asarray(scores, dtype=np.float64)[order]
    at_conf = np.interp(np.linspace(0.0, 1.0, RECALL_POINTS), recall, conf, right=0.0)
    nonzero = np.nonzero(at_conf)[0]
    last, first = (int(nonzero[-1]) if len(nonzero) else 0), int(round(100 * MIN_RECALL)) + 1
    if last < first:
        return np.ones(k)
    matched = hits == 1
    tp_conf, tp_err = conf[matched], errors[order][matched]
    out = np.empty(k)
    for j in range(k):
        along = np.interp(at_conf[::-1], tp_conf[::-1], _cummean(tp_err[:, j])[::-1])[::-1]
        out[j] = along[first:last + 1].mean()
    return out


@dataclass
class _Detections:
    """One protocol's detections over the split."""

    scores: list[float] = field(default_factory=list)
    # Per detection and DISTANCES_M: 1 true positive, 0 false positive, -1 ignored (matched
    # to a box the protocol ignores).
    state: list[list[int]] = field(default_factory=list)
    n_true: int = 0
    # Per detection: its (centre, scale, orientation) errors as a true positive at 2 m, NaN
    # where it is none.
    errors: list[tuple[float, float, float]] = field(default_factory=list)


@dataclass
class _Panoptic:
    iou_sum: float = 0.0
    tp: int = 0
    fp: int = 0
    fn: int = 0


def _match(preds: list[Vehicle], truths: list[tuple], threshold: float):
    """Greedy by score: for each prediction the index of the nearest untaken truth closer
    than ``threshold`` (or None)."""
    taken = np.zeros(len(truths), dtype=bool)
    xy = np.array([t[:2] for t in truths], dtype=np.float64).reshape(-1, 2)
    out = []
    for p in preds:
        if len(truths) == 0:
            out.append(None)
            continue
        d = np.hypot(xy[:, 0] - p.x, xy[:, 1] - p.y)
        d[taken] = np.inf
        j = int(np.argmin(d))
        if d[j] < threshold:
            taken[j] = True
            out.append(j)
        else:
            out.append(None)
    return out


class InstanceCounts:
    """Detections and panoptic counts per protocol, summed over frames."""

    def __init__(self, grid: BevGrid) -> None:
        self.grid = grid
        self.detections = {p: _Detections() for p in PROTOCOLS}
        self.panoptic = {p: _Panoptic() for p in PROTOCOLS}
        self.frames = 0

    def update(self, predicted: list[Vehicle], predicted_map: np.ndarray | None,
               boxes: list[EgoBox], true_map: np.ndarray, true_visibility: np.ndarray
               ) -> None:
        """One frame: its predicted vehicles and instance map (Y, X; vehicle k has label
        k + 1), its ground-truth boxes and instance map with the visibility map (Y, X).
        ``predicted_map`` None (boxes only, as a recorded Detection3DArray holds): the frame
        counts for detection only."""
        g = self.grid
        truths = [box_params(b) + (int(b.visibility),) for b in boxes
                  if g.xmin <= b.center[0] < g.xmax and g.ymin <= b.center[1] < g.ymax]
        # Matched strongest first, equal scores the later one first (the devkit's order);
        # counted in the order given, as the devkit lists them.
        rank = devkit_order(np.array([v.score for v in predicted], dtype=np.float64))
        preds = [predicted[i] for i in rank]
        position = np.empty(len(rank), dtype=np.int64)
        position[rank] = np.arange(len(rank))
        for proto in PROTOCOLS:
            det = self.detections[proto]
            hidden = [proto == "filtered" and t[5] == 1 for t in truths]
            det.n_true += sum(not h for h in hidden)
            matches = [_match(preds, truths, d) for d in DISTANCES_M]
            i_tp = DISTANCES_M.index(TP_DISTANCE_M)
            for i in position:
                p = preds[i]
                state = [-1 if m[i] is not None and hidden[m[i]] else int(m[i] is not None)
                         for m in matches]
                det.scores.append(p.score)
                det.state.append(state)
                if state[i_tp] == 1:
                    x, y, yaw, length, width, _ = truths[matches[i_tp][i]]
                    det.errors.append((math.hypot(p.x - x, p.y - y),
                                       1.0 - aligned_iou(p.length, p.width, length, width),
                                       yaw_error(p.yaw, yaw)))
                else:
                    det.errors.append((math.nan, math.nan, math.nan))
            if predicted_map is not None:
                self._panoptic(proto, predicted_map, true_map, true_visibility)
        self.frames += 1

    def _panoptic(self, proto: str, pred: np.ndarray, true: np.ndarray, vis: np.ndarray
                  ) -> None:
        pan = self.panoptic[proto]
        pred, true = pred.astype(np.int64).ravel(), true.astype(np.int64).ravel()
        n_p, n_t = int(pred.max(initial=0)) + 1, int(true.max(initial=0)) + 1
        void = np.zeros(true.shape, dtype=bool)
        if proto == "filtered":
            void = (vis.ravel() == 1) & (true > 0)
        pair = np.bincount(pred * n_t + true, minlength=n_p * n_t).reshape(n_p, n_t)
        pred_area = np.bincount(pred[~void], minlength=n_p)  # void cells left out
        pred_void = np.bincount(pred[void], minlength=n_p)
        true_area = np.bincount(true, minlength=n_t)
        true_hidden = np.zeros(n_t, dtype=bool)
        if proto == "filtered":
            true_hidden[np.unique(true[void])] = True
        inter = pair[1:, 1:].astype(np.float64)
        union = pred_area[1:, None] + true_area[None, 1:] - inter
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
        iou[:, true_hidden[1:]] = 0.0
        matched = iou > 0.5  # at most one per row and column
        pan.iou_sum += float(iou[matched].sum())
        pan.tp += int(matched.sum())
        total_pred = pred_area[1:] + pred_void[1:]
        present = total_pred > 0
        mostly_void = pred_void[1:] > 0.5 * np.maximum(total_pred, 1)
        pan.fp += int((present & ~matched.any(axis=1) & ~mostly_void).sum())
        counted = (true_area[1:] > 0) & ~true_hidden[1:]
        pan.fn += int((counted & ~matched.any(axis=0)).sum())

    def merge(self, other: "InstanceCounts") -> "InstanceCounts":
        for p in PROTOCOLS:
            a, b = self.detections[p], other.detections[p]
            a.scores += b.scores
            a.state += b.state
            a.n_true += b.n_true
            a.errors += b.errors
            x, y = self.panoptic[p], other.panoptic[p]
            x.iou_sum += y.iou_sum
            x.tp += y.tp
            x.fp += y.fp
            x.fn += y.fn
        self.frames += other.frames
        return self

    def result(self) -> dict[str, dict]:
        """Per protocol: ap per threshold, map, the 2 m errors, pq / sq / rq and counts."""
        out = {}
        for p in PROTOCOLS:
            det, pan = self.detections[p], self.panoptic[p]
            scores = np.array(det.scores, dtype=np.float64)
            state = np.array(det.state, dtype=np.int64).reshape(-1, len(DISTANCES_M))
            ap = {}
            for i, d in enumerate(DISTANCES_M):
                counted = state[:, i] >= 0
                ap[f"{d:g}"] = average_precision(scores[counted], state[counted, i] == 1,
                                                 det.n_true)
            err = np.array(det.errors, dtype=np.float64).reshape(-1, 3)
            at_tp = state[:, DISTANCES_M.index(TP_DISTANCE_M)]
            counted = at_tp >= 0
            mean = true_positive_errors(scores[counted], at_tp[counted] == 1, err[counted],
                                        det.n_true)
            denom = pan.tp + 0.5 * pan.fp + 0.5 * pan.fn
            sq = pan.iou_sum / pan.tp if pan.tp else float("nan")
            rq = pan.tp / denom if denom else float("nan")
            out[p] = {"map": float(np.mean(list(ap.values()))), "ap": ap,
                      "translation_error_m": float(mean[0]), "scale_error": float(mean[1]),
                      "orientation_error_rad": float(mean[2]),
                      "pq": sq * rq if pan.tp else (0.0 if denom else float("nan")),
                      "sq": sq, "rq": rq,
                      "detections": int((state[:, DISTANCES_M.index(TP_DISTANCE_M)] >= 0)
                                        .sum()), "true_boxes": int(det.n_true),
                      "panoptic": {"tp": pan.tp, "fp": pan.fp, "fn": pan.fn}}
        return out

    def to_dict(self) -> dict:
        """The ``instances`` section of `eval --json`; NaN (nothing to score) as null."""
        def clean(v):
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            return None if isinstance(v, float) and not math.isfinite(v) else v
        return clean(self.result()) | {"frames": self.frames}


def format_instance_table(results: dict[str, InstanceCounts]) -> str:
    """One row per checkpoint: mAP, AP at each distance, the 2 m errors and PQ / SQ / RQ,
    filtered then unfiltered."""
    cols = ["mAP"] + [f"AP{d:g}" for d in DISTANCES_M] + ["ATE", "ASE", "AOE", "PQ", "SQ",
                                                           "RQ"]
    lines = [f"{'checkpoint':<28}{'':<11}" + "".join(f"{c:>7}" for c in cols)]
    for name, counts in results.items():
        res = counts.result()
        label = name if len(name) <= 27 else "..." + name[-24:]
        for p in ("filtered", "unfiltered"):
            r = res[p]
            vals = [r["map"]] + list(r["ap"].values())
            cells = [f"{100 * v:>7.1f}" for v in vals]
            cells += [f"{r[k]:>7.2f}" for k in ("translation_error_m", "scale_error",
                                                "orientation_error_rad")]
            cells += [f"{100 * r[k]:>7.1f}" for k in ("pq", "sq", "rq")]
            lines.append(f"{label:<28}{p:<11}" + "".join(cells))
            label = ""
    lines.append("AP, PQ, SQ, RQ in %; ATE in m, ASE 1 - IoU, AOE in rad (modulo pi), true "
                 f"positives at {TP_DISTANCE_M:g} m")
    return "\n".join(lines)
