"""`oebevseg demo` (`make demo`) end to end on a minimal world: a real bev_node process fed by a
real replay process, its outputs recorded, scored and compared with eval-bag."""

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from bags.reading import open_bag
from bags.typestore import TYPESTORE
from live_runtime.topics import DETECTIONS_OUT, GRID_OUT, GT_TOPIC, HEATMAP_OUT, OBJECTS_OUT
from msg_adapters.common import header_stamp_ns
from msg_adapters.grid import occupancy_to_array

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    env = dict(os.environ)
    env.pop("ROS_DOMAIN_ID", None)  # the demo picks its own
    res = subprocess.run([sys.executable, "-m", "oebevseg_ros.cli", "demo", "--out", str(out),
                          "--scenes", "1", "--samples-per-scene", "3", "--image-size",
                          "480x270", "--pictures", "2", "--quiet"], env=env,
                         capture_output=True, text=True, timeout=400)
    return out, res


def stamps(bag: Path, topic: str) -> list[int]:
    reader = open_bag(bag, verify=False)
    try:
        return [header_stamp_ns(TYPESTORE.deserialize_cdr(raw, c.msgtype))
                for c, _, raw in reader.messages() if c.topic == topic]
    finally:
        reader.close()


def test_the_demo_runs_every_stage_and_says_what_it_did(demo):
    out, res = demo
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "Traceback" not in res.stderr
    text = res.stdout
    for n in range(1, 7):
        assert f"[{n}/6]" in text
    assert "bev_node stopped on SIGINT, exit 0" in text
    assert "live = eval-bag: the same cells on every published keyframe" in text
    assert "live = eval-bag, vehicles: the same boxes on every published keyframe" in text
    table = [line for line in text.splitlines() if line.startswith(("bev_node (recorded",
                                                                    "eval-bag, same"))]
    assert len(table) == 4  # the IoU rows, then the instance rows (filtered first)
    live_inst, eval_inst = (line.split()[-11:-3] for line in table[2:])
    # mAP, AP at each distance and the 2 m errors, filtered: the same boxes to within 0.02
    assert all(abs(float(a) - float(b)) <= 0.3 for a, b in zip(live_inst, eval_inst))
    assert "mAP" in text and "PQ" in text
    table = table[:2]
    live_row, eval_row = (line.split()[-8:] for line in table)
    assert live_row == eval_row  # the same IoU, both protocols, every zone
    assert all(0.0 <= float(v) <= 100.0 for v in live_row if v != "nan")
    assert "IoU in %" in text and "ground truth rasterised by cell centre" in text


def test_the_recorded_bag_holds_the_node_s_grids_at_keyframe_stamps(demo):
    out, res = demo
    assert res.returncode == 0, res.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    keyframes = stamps(out / "bags" / "scene-0001", GT_TOPIC)
    assert results["keyframes"] == len(keyframes) == 3
    assert results["published"] + results["dropped"] == 3 and results["published"] >= 1
    assert f"published {results['published']} of 3 keyframes" in res.stdout
    assert results["live_equals_eval_bag"] is True and results["differing_cells"] == 0
    assert results["live_objects_equal_eval_bag"] is True
    assert results["differing_object_frames"] == 0
    live = out / "live"
    grid_stamps = stamps(live, GRID_OUT)
    assert set(grid_stamps) <= set(keyframes) and len(set(grid_stamps)) == results["published"]
    assert sorted(stamps(live, HEATMAP_OUT)) == sorted(grid_stamps)
    assert stamps(live, "/diagnostics")
    reader = open_bag(live)  # the CRCs were filled in: verify passes
    try:
        for c, _, raw in reader.messages():
            if c.topic == GRID_OUT:
                values, info = occupancy_to_array(TYPESTORE.deserialize_cdr(raw, c.msgtype))
                assert values.shape == (200, 200) and values.min() >= 0
                assert values.max() <= 100 and values.max() > 50  # it sees some vehicles
    finally:
        reader.close()
    counts = results["checkpoints"]["bev_node (recorded live)"]
    same = results["checkpoints"]["eval-bag, same keyframes"]
    assert counts["intersection"] == same["intersection"] and counts["union"] == same["union"]
    for p in ("filtered", "unfiltered"):
        # The same boxes to within 0.02 (the node's model process runs one thread, eval-bag's
        # more: their floats differ in the last bits), so the APs to within a hair.
        assert counts["instances"][p]["ap"] == pytest.approx(same["instances"][p]["ap"],
                                                             abs=2e-3)
        assert counts["instances"][p]["true_boxes"] == same["instances"][p]["true_boxes"] > 0
    assert sorted(stamps(live, DETECTIONS_OUT)) == sorted(grid_stamps)
    assert len(stamps(live, OBJECTS_OUT)) == len(grid_stamps)  # a MarkerArray has no header
    assert counts["frames"] == results["published"]


def test_the_demo_writes_pictures_and_leaves_no_process_or_staging(demo):
    out, res = demo
    assert res.returncode == 0, res.stderr[-3000:]
    pics = sorted((out / "pictures").glob("*.png"))
    assert 1 <= len(pics) <= 2
    for p in pics:
        img = cv2.imread(str(p))
        assert img is not None and img.shape[1] == 1200 and img.shape[0] > 600
        assert img.std() > 10  # not a blank sheet
    assert not list(out.glob(".partial-*")) and not list(out.rglob(".partial-*"))
    mine = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout
    assert mine.strip() == "", f"processes left behind: {mine}"
    assert (out / "bev_node.log").read_text().strip()
    assert np.isfinite(json.loads((out / "results.json").read_text())["checkpoints"][
        "bev_node (recorded live)"]["iou"]["unfiltered"]["all"])


def test_an_earlier_run_s_pictures_are_replaced_but_nothing_else_is_touched(tmp_path):
    from oebevseg_ros.demo import DemoError, clear_pictures

    pics = tmp_path / "pictures"
    pics.mkdir()
    (pics / "old.png").write_bytes(b"png")
    clear_pictures(pics)
    assert list(pics.iterdir()) == []
    (pics / "notes.txt").write_text("mine")
    (pics / "a.png").write_bytes(b"png")
    with pytest.raises(DemoError, match="other than the demo's pictures"):
        clear_pictures(pics)
    assert sorted(p.name for p in pics.iterdir()) == ["a.png", "notes.txt"]


def test_an_earlier_demo_recording_without_the_mark_is_replaced_and_nothing_else(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from msg_adapters.msg_types import T_OCCUPANCY_GRID
    from oebevseg_ros.demo import RECORDED
    from oebevseg_ros.live_run import forget_unmarked_recording

    def unmarked(path, topics):
        with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            for t in topics:
                w.add_connection(t, T_OCCUPANCY_GRID, typestore=TYPESTORE)
        return path

    old = unmarked(tmp_path / "live", [GRID_OUT, "/diagnostics"])
    forget_unmarked_recording(old, set(RECORDED))
    assert not old.exists()  # the demo's own topics only: an earlier demo's recording
    theirs = unmarked(tmp_path / "theirs", [GRID_OUT, "/LIDAR_TOP"])
    forget_unmarked_recording(theirs, set(RECORDED))
    assert (theirs / "metadata.yaml").is_file()  # another topic: not ours to remove
