"""bev_node's parameter values -> the model and the live pipeline, without ROS: where the
model runs, the rig, the input topics by role and the loop's configuration."""

from __future__ import annotations

import logging
import os

from live_runtime.pipeline import LiveConfig, LivePipeline
from live_runtime.topics import LiveTopics, missing_sensor
from oebevseg_core.instances import InstanceConfig
from oebevseg_ros.package_files import resolve_package_url
from oebevseg_ros.params import model_layout

log = logging.getLogger("bev_node")


class StartupError(Exception):
    """A configuration the node cannot start with; the message names it."""


def open_model(v: dict):
    """The checkpoint or exported model in model processes (``ModelPool``) or in the node
    (``InThreadModel``) on ``device`` through ``backend``, with the threads set as the
    parameters say."""
    try:
        checkpoint = resolve_package_url(v["checkpoint"])
    except FileNotFoundError as e:
        raise StartupError(f"checkpoint {e}") from None
    if not os.path.isfile(checkpoint):  # said at once, before PyTorch or a model process
        raise StartupError(f"checkpoint {checkpoint} does not exist" if not
                           os.path.exists(checkpoint) else
                           f"checkpoint {checkpoint} is not a file")
    import torch

    from live_runtime.model_process import InThreadModel, ModelPool, ModelProcessError
    from oebevseg_core.deploy.backends import backend_for
    from oebevseg_core.engine.device import resolve_device

    try:
        device = resolve_device(v["device"])
        workers, threads = model_layout(v["model_workers"], v["torch_threads"],
                                        v["model_process"], device.type, os.cpu_count() or 2)
    except ValueError as e:
        raise StartupError(str(e)) from None
    try:
        backend = backend_for(checkpoint, v["backend"], v["bf16"])
    except ValueError as e:
        raise StartupError(str(e)) from None
    torch.set_num_threads(threads)
    if not v["model_process"]:
        return InThreadModel(checkpoint, device, v["bf16"], backend)
    try:  # the children load the checkpoint and send its config; this process needs no model
        return ModelPool(checkpoint, str(device), threads, v["bf16"], workers,
                         reply_timeout_s=v["model_timeout_s"] or None, backend=backend)
    except ModelProcessError as e:
        raise StartupError(str(e)) from None


def uses_pointcloud(v: dict, model_cfg, rig) -> bool:
    """Whether the node subscribes ~/input/pointcloud: a camera + LiDAR model's input, and
    the reference for the others unless ``reference`` names a camera (or a rig without a
    LiDAR leaves none)."""
    if model_cfg.modality.uses_lidar or v["reference"] == "pointcloud":
        return True
    return v["reference"] == "auto" and (rig is None or rig.ego_T_lidar is not None)


def live_topics(v: dict, model_cfg, rig) -> LiveTopics:
    """Input topics by role, the node's own names (``LiveTopics.node_inputs``): the
    ``cameras``, the point cloud where ``uses_pointcloud``, the radars of a radar model (the
    ``radars`` with calibration from TF, the rig's otherwise), /tf_static with calibration
    from TF. Ego motion: /tf or ~/input/odometry, as ``ego_motion_source`` says."""
    motion = v["ego_motion_source"]
    radars = (v["radars"] if rig is None else list(rig.ego_T_radars)) \
        if model_cfg.modality.uses_radar else ()
    topics = LiveTopics.node_inputs(v["cameras"], v["image_transport"],
                                    lidar=uses_pointcloud(v, model_cfg, rig), radars=radars,
                                    odom=motion == "odom", tf=motion == "tf",
                                    tf_static=rig is None)
    problem = missing_sensor(model_cfg.modality, topics, rig,
                             f"the rig {v['rig_calibration']}")
    if problem:
        raise StartupError(f"checkpoint {v['checkpoint']}: {problem}")
    return topics


def live_config(v: dict, topics: LiveTopics) -> LiveConfig:
    """The loop's configuration; ``topics`` as the node subscribes them (resolved)."""
    reference = v["reference"]
    if reference == "auto":
        reference = "pointcloud" if topics.lidar else v["cameras"][0]
    reference = topics.lidar if reference == "pointcloud" else topics.images[reference]
    offsets = dict(zip(topics.images.values(), (int(ms * 1e6) for ms in
                                                v["camera_offsets_ms"])))
    return LiveConfig(reference=reference, slop_ns=int(v["slop_ms"] * 1e6),
                      max_delay_ns=int(v["max_delay_ms"] * 1e6), queue_size=v["queue_size"],
                      offsets_ns=offsets, stale_timeout_ns=int(v["stale_timeout_s"] * 1e9),
                      degraded_mode=v["degraded_mode"], threshold=v["threshold"],
                      bf16=v["bf16"], world_frame=v["world_frame"], frame_id=v["frame_id"],
                      max_cloud_points=v["max_cloud_points"],
                      output_timeout_ns=int(v["output_timeout_s"] * 1e9),
                      instances=InstanceConfig(kernel=v["peak_kernel"],
                                               threshold=v["peak_threshold"]))


def open_pipeline(v: dict, resolve=None):
    """(the model's host, the LivePipeline) for parameter values ``v``; StartupError (or a
    checkpoint's or rig's own error) for what cannot start. The rig is read first: its
    errors are quick, the model's load is not. ``resolve`` (the node's
    ``resolve_topic_name``) turns every input topic, the reference included, into the name
    the node's remappings give it."""
    from oebevseg_core.rig_yaml import check_rig_grid, load_rig

    rig = load_rig(v["rig_calibration"], tuple(v["cameras"])) \
        if v["extrinsics_source"] == "rig" else None
    model = open_model(v)
    try:
        need = model.cameras
        if need is not None and need != len(v["cameras"]):
            raise StartupError(f"model {v['checkpoint']} takes {need} cameras but cameras "
                               f"lists {len(v['cameras'])} ({', '.join(v['cameras'])})")
        if rig is not None:
            note = check_rig_grid(rig, model.model_config.grid, v["rig_calibration"])
            if note:
                log.warning(note)
        topics = live_topics(v, model.model_config, rig)
        if resolve is not None:
            topics = topics.resolved(resolve)
        cfg = live_config(v, topics)
        try:
            pipeline = LivePipeline(model.model_config, rig, topics, cfg,
                                    predictor=model.predict)
        except ValueError as e:
            raise StartupError(str(e)) from None
        if cfg.reference not in pipeline.loop.sync_topics():
            raise StartupError(f"reference {cfg.reference!r} is not one of the synchronised "
                               f"topics {pipeline.loop.sync_topics()}")
    except BaseException:
        model.close()
        raise
    return model, pipeline
