"""The mapping node: its own process (torch training must not share the graph node's GIL), a Zenoh client.

It listens to the keyframes the front-ends send (for their images) and to the graph node's outputs: poses
(which keyframes the graph took, and their latest estimates) and submap anchors (which keyframe opens which
submap, and where every submap is). Zenoh's FIFO channels buffer all of it; the main loop decodes, hands it to
one :class:`~msn_backend.submaps.mapper.Mapper` per robot, trains the active submaps between messages and answers
the render and map-state queryables.
"""

from __future__ import annotations

import bisect
import json
import logging
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import zenoh

from factors.builders import pose3_from_array
from msn_backend import schema
from msn_backend.config import Config
from msn_backend.geometry import matrix_from_pose
from msn_backend.imaging import decode_depth_png, decode_rgb, scale_intrinsics
from msn_backend.schema import (
    Event,
    EventKind,
    Keyframe,
    MapCloud,
    PoseUpdate,
    RenderReply,
    RenderRequest,
    SubmapAnchors,
)
from msn_backend.storage.submaps import SubmapStore
from msn_backend.submaps.mapper import MapKeyframe, Mapper
from msn_backend.submaps.render import Pinhole
from msn_backend.submaps.submap import SubmapState
from msn_backend.wire import Keys, client_config

log = logging.getLogger(__name__)

CHANNEL = 10_000
IDLE_S = 0.005
PARENT_CHECK_S = 1.0
MAX_POSED = 10_000
MAX_WAITING_IMAGES = 256


def tensor_from_pose(pose: schema.Pose) -> torch.Tensor:
    """4x4 float64, as the mapper keeps poses."""
    return torch.from_numpy(matrix_from_pose(pose))


def tensor_from_row(row: np.ndarray) -> torch.Tensor:
    """[x y z qx qy qz qw] (a PoseUpdate row) -> 4x4 float64."""
    return torch.from_numpy(np.ascontiguousarray(pose3_from_array(row).matrix()))


@dataclass
class RobotMap:
    """One robot's mapper and what the graph node said about its submaps."""

    mapper: Mapper
    anchors: list[tuple[int, int]]
    """Sorted (anchor keyframe id, submap id)."""
    T_world_submap: dict[int, torch.Tensor]

    def submap_of(self, kf_id: int) -> int | None:
        """The submap with the latest anchor at or before ``kf_id`` (keyframe ids grow along a robot's path)."""
        i = bisect.bisect_right(self.anchors, (kf_id, float("inf"))) - 1
        return self.anchors[i][1] if i >= 0 else None


class MappingNode:
    def __init__(self, cfg: Config, session: zenoh.Session, run_dir: Path | None, parent_pid: int | None = None):
        self.cfg = cfg
        self.keys = Keys(cfg.zenoh.prefix)
        self.session = session
        self.run_dir = run_dir
        self.parent_pid = parent_pid
        self.stop = threading.Event()
        self.robots: dict[str, RobotMap] = {}
        self.images: dict[tuple[str, int], MapKeyframe] = {}
        """Decoded keyframes waiting for the graph node to take them (their first PoseUpdate)."""
        self.posed: dict[tuple[str, int], torch.Tensor] = {}
        """Keyframes the graph took whose images have not arrived yet."""
        self.stats = {"keyframes": 0, "rejected": 0, "train_steps": 0, "renders": 0, "clouds": 0}
        self._clouds: dict[tuple[str, int], tuple[float, torch.Tensor, torch.Tensor]] = {}

    def _robot(self, robot: str) -> RobotMap:
        if robot not in self.robots:
            store = SubmapStore(self.run_dir, robot=robot) if self.run_dir is not None else None
            seed = len(self.robots)
            self.robots[robot] = RobotMap(Mapper(self.cfg.submaps, seed=seed, store=store), [], {})
        return self.robots[robot]

    # -- inputs -------------------------------------------------------------------------------------------

    def on_keyframe(self, msg: Keyframe) -> None:
        if msg.rgb is None or msg.intrinsics is None:
            return  # a pose-only keyframe has nothing to map
        try:
            rgb = decode_rgb(msg.rgb)
            depth = decode_depth_png(msg.depth) if msg.depth is not None else np.zeros(rgb.shape[:2], np.float32)
            k = msg.intrinsics
            if rgb.shape[:2] != (k.height, k.width) or depth.shape != rgb.shape[:2]:
                raise ValueError(f"images of {rgb.shape[:2]} / {depth.shape} for intrinsics {k.width}x{k.height}")
        except ValueError as exc:
            self.stats["rejected"] += 1
            self._event(EventKind.INPUT_REJECTED, f"keyframe {msg.robot}/{msg.id} not mapped: {exc}", msg.robot)
            return
        width = self.cfg.submaps.image_width
        if 0 < width < k.width:  # training samples pixels: past the rendered resolution they only cost memory
            height = round(k.height * width / k.width)
            rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST_EXACT)
            k = scale_intrinsics(k, width, height)
        cam = Pinhole(k.fx, k.fy, k.cx, k.cy, k.width, k.height)
        kf = MapKeyframe(
            kf_id=msg.id,
            rgb=torch.from_numpy(rgb).float() / 255.0,
            depth=torch.from_numpy(depth),
            T_world_cam=tensor_from_pose(msg.T_world_cam),
            cam=cam,
        )
        T = self.posed.pop((msg.robot, msg.id), None)
        if T is not None:
            self._take(msg.robot, kf, T)
        else:
            self.images[(msg.robot, msg.id)] = kf
            while len(self.images) > MAX_WAITING_IMAGES:  # keyframes the graph never took (it rejected them)
                self.images.pop(next(iter(self.images)))

    def on_anchors(self, msg: SubmapAnchors) -> None:
        rm = self._robot(msg.robot)
        moved = {}
        for i, sid in enumerate(msg.submap_ids):
            T = tensor_from_pose(msg.T_world_submap[i])
            rm.T_world_submap[sid] = T
            moved[sid] = T
            if msg.anchor_ids and (msg.anchor_ids[i], sid) not in rm.anchors:
                bisect.insort(rm.anchors, (msg.anchor_ids[i], sid))
        rm.mapper.reanchor(moved)

    def on_poses(self, msg: PoseUpdate) -> None:
        rm = self._robot(msg.robot)
        rows = msg.poses.to_numpy()
        known = {}
        for kf_id, row in zip(msg.ids, rows, strict=True):
            T = tensor_from_row(row)
            kf = self.images.pop((msg.robot, kf_id), None)
            if kf is not None:
                self._take(msg.robot, kf, T)
            elif kf_id in rm.mapper.keyframes:
                known[kf_id] = T
            elif rm.submap_of(kf_id) is not None:
                # Taken by the graph before its image reached us (the two come on different channels).
                self.posed[(msg.robot, kf_id)] = T
                while len(self.posed) > MAX_POSED:
                    self.posed.pop(next(iter(self.posed)))
        rm.mapper.update_poses(known)

    def _take(self, robot: str, kf: MapKeyframe, T_world_cam: torch.Tensor) -> None:
        """A keyframe the graph has taken goes to the submap whose anchor comes at or before it."""
        rm = self._robot(robot)
        submap_id = rm.submap_of(kf.kf_id)
        if submap_id is None:
            return
        kf.T_world_cam = T_world_cam
        before = rm.mapper.active
        if rm.mapper.add_keyframe(kf, submap_id=submap_id) is not None:
            if submap_id in rm.T_world_submap:
                rm.mapper.reanchor({submap_id: rm.T_world_submap[submap_id]})
            if before is not None:
                self._event(EventKind.SUBMAP_FROZEN, f"submap {before.id} frozen", robot, submap=before.id)
            self._event(
                EventKind.SUBMAP_CREATED,
                f"submap {submap_id} created on keyframe {kf.kf_id}",
                robot,
                submap=submap_id,
                anchor=kf.kf_id,
            )
        self.stats["keyframes"] += 1

    # -- queries ------------------------------------------------------------------------------------------

    def render(self, req: RenderRequest) -> RenderReply:
        robot = req.robot or next((r for r, rm in self.robots.items() if rm.mapper.submaps), "")
        if robot not in self.robots or not self.robots[robot].mapper.submaps:
            raise LookupError(f"no map yet{' for robot ' + robot if robot else ''}")
        mapper = self.robots[robot].mapper
        k = req.intrinsics
        cam = Pinhole(k.fx, k.fy, k.cx, k.cy, k.width, k.height)
        T = tensor_from_pose(req.T_world_cam)
        submap = mapper.submap_for(T)
        rgb, depth = mapper.render(T, cam)
        self.stats["renders"] += 1
        rgb8 = (rgb.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).numpy()
        return RenderReply(
            robot=robot,
            submap_id=submap.id,
            rgb=schema.Array.from_numpy(rgb8),
            depth=schema.Array.from_numpy(depth.numpy().astype(np.float32)),
        )

    def cloud(self, scale: float) -> MapCloud:
        """Points on every submap's surface in the world frame (see ``SubmapMapper.surface_points``). A frozen
        submap's points are rendered once and moved with its anchor after that."""
        robots, parts = [], []
        for robot, rm in self.robots.items():
            for s in rm.mapper.submaps:
                cached = self._clouds.get((robot, s.id))
                if cached is None or cached[0] != scale:
                    p, c = rm.mapper.surface_points(s.id, scale)
                    cached = (scale, p, (c.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8))
                    if s.state is SubmapState.FROZEN:
                        self._clouds[(robot, s.id)] = cached
                _, p, c = cached
                T = s.T_world_submap.to(torch.float64)
                parts.append((len(robots), (p @ T[:3, :3].T + T[:3, 3]).to(torch.float32).numpy(), c.numpy()))
            robots.append(robot)
        self.stats["clouds"] += 1
        pts = np.concatenate([p for _, p, _ in parts]) if parts else np.zeros((0, 3), np.float32)
        col = np.concatenate([c for _, _, c in parts]) if parts else np.zeros((0, 3), np.uint8)
        who = np.concatenate([np.full(len(p), i, np.uint8) for i, p, _ in parts]) if parts else np.zeros(0, np.uint8)
        return MapCloud(
            robots=robots,
            robot_of=schema.Array.from_numpy(who),
            points=schema.Array.from_numpy(pts),
            colours=schema.Array.from_numpy(col),
        )

    def map_state(self) -> dict:
        robots = {}
        for robot, rm in self.robots.items():
            m = rm.mapper
            robots[robot] = {
                "submaps": [
                    {
                        "id": s.id,
                        "state": s.state.value,
                        "anchor_kf": s.anchor_key,
                        "keyframes": len(s.keyframes),
                        "T_world_submap": s.T_world_submap.tolist(),
                    }
                    for s in m.submaps
                ],
                "iterations": m.iterations,
                "distill_steps": m.distill_steps,
                "resident_frozen_mb": m.resident_frozen_mb(),
            }
        return {"robots": robots, "waiting_images": len(self.images), **self.stats}

    # -- loop ---------------------------------------------------------------------------------------------

    def run(self) -> int:
        s = self.session
        k = self.keys
        keyframes = s.declare_subscriber(k.inbound_kind_all("keyframe"), zenoh.handlers.FifoChannel(CHANNEL))
        poses = s.declare_subscriber(k.out_all("poses"), zenoh.handlers.FifoChannel(CHANNEL))
        anchors = s.declare_subscriber(k.out_all("submaps"), zenoh.handlers.FifoChannel(CHANNEL))
        renders = s.declare_queryable(k.render, zenoh.handlers.FifoChannel(64))
        states = s.declare_queryable(k.map_state, zenoh.handlers.FifoChannel(64))
        clouds = s.declare_queryable(k.map_cloud, zenoh.handlers.FifoChannel(8))
        token = s.liveliness().declare_token(k.mapping_alive)
        print(f"msn-backend mapping ready: device {self.cfg.submaps.device}", flush=True)
        next_parent_check = time.monotonic() + PARENT_CHECK_S
        try:
            while not self.stop.is_set():
                busy = self._drain(keyframes, poses, anchors)
                busy |= self._answer(renders, states, clouds)
                if self._train():
                    busy = True
                if not busy:
                    time.sleep(IDLE_S)
                if self.parent_pid is not None and time.monotonic() > next_parent_check:
                    next_parent_check = time.monotonic() + PARENT_CHECK_S
                    if os.getppid() != self.parent_pid:
                        log.warning("the backend that started this mapping node is gone: stopping")
                        break
            self._save()
            print(f"msn-backend mapping stopped: {json.dumps(self.map_state())}", flush=True)
            token.undeclare()
            return 0
        finally:
            s.close()

    def _drain(self, keyframes, poses, anchors) -> bool:
        """Poses are taken off their channel first and handled last: the graph node publishes a submap's anchor
        before the poses that refer to it, so by then every anchor they need has been read."""
        updates = self._take_all(poses, PoseUpdate)
        new_anchors = self._take_all(anchors, SubmapAnchors)
        images = self._take_all(keyframes, Keyframe)
        for msg in new_anchors:
            self.on_anchors(msg)
        for msg in images:
            self.on_keyframe(msg)
        for msg in updates:
            self.on_poses(msg)
        return bool(updates or new_anchors or images)

    def _take_all(self, channel, kind: type) -> list:
        out = []
        while (sample := channel.try_recv()) is not None:
            try:
                msg = schema.decode_with_encoding(
                    sample.payload.to_bytes(), str(sample.encoding), max_bytes=self.cfg.storage.max_message_bytes
                )
            except schema.SchemaError:
                continue  # the graph node rejects it, with the reason, for everyone
            if isinstance(msg, kind):
                out.append(msg)
        return out

    def _answer(self, renders, states, clouds) -> bool:
        busy = False
        while (q := renders.try_recv()) is not None:
            busy = True
            try:
                payload = q.payload.to_bytes() if q.payload is not None else b""
                req = schema.decode(payload, RenderRequest, max_bytes=1 << 20)
                reply = self.render(req)
            except (schema.SchemaError, LookupError) as exc:
                q.reply_err(json.dumps({"error": str(exc)}))
                continue
            q.reply(self.keys.render, schema.encode(reply), encoding=zenoh.Encoding(schema.encoding_of(RenderReply)))
        while (q := states.try_recv()) is not None:
            busy = True
            q.reply(self.keys.map_state, json.dumps(self.map_state()), encoding=zenoh.Encoding("application/json"))
        while (q := clouds.try_recv()) is not None:
            busy = True
            try:  # optional JSON payload {"scale": s}: the renders' image scale
                ask = json.loads(q.payload.to_bytes()) if q.payload is not None and len(q.payload.to_bytes()) else {}
                scale = float(ask.get("scale", self.cfg.ros2.cloud_scale))
                if not 0.0 < scale <= 1.0:
                    raise ValueError(f"scale must be in (0, 1], got {scale}")
                reply = self.cloud(scale)
            except Exception as exc:  # noqa: BLE001 - a failed query is answered with why, the node goes on
                q.reply_err(json.dumps({"error": f"{type(exc).__name__}: {exc}"}))
                continue
            q.reply(self.keys.map_cloud, schema.encode(reply), encoding=zenoh.Encoding(schema.encoding_of(MapCloud)))
        return busy

    def _train(self) -> bool:
        """One step for every robot with an active submap."""
        trained = False
        for rm in self.robots.values():
            if rm.mapper.active is not None:
                rm.mapper.train_step()
                self.stats["train_steps"] += 1
                trained = True
        return trained

    def _save(self) -> None:
        """Every submap to the run directory at shutdown (frozen or not), for inspection and later sessions."""
        if self.run_dir is None:
            return
        for rm in self.robots.values():
            m = rm.mapper
            for s in m.submaps:
                if s.state is not SubmapState.OFFLOADED and m.store is not None:
                    m.store.save(s)

    def _event(self, kind: EventKind, message: str, robot: str, **details) -> None:
        ev = Event(stamp_ns=time.time_ns(), kind=kind, message=message, robot=robot, source="mapping", details=details)
        self.session.put(
            self.keys.out(robot or "backend", "events"),
            schema.encode(ev),
            encoding=zenoh.Encoding(schema.encoding_of(Event)),
        )


def run_mapping_node(cfg: Config, connect: list[str], run_dir: str | Path | None, parent_pid: int | None) -> int:
    # client_config: client mode on the given loopback endpoints, multicast and gossip scouting off
    session = zenoh.open(client_config(connect))
    node = MappingNode(cfg, session, Path(run_dir) if run_dir else None, parent_pid)
    signal.signal(signal.SIGINT, lambda *_: node.stop.set())
    signal.signal(signal.SIGTERM, lambda *_: node.stop.set())
    return node.run()
