"""The world in Foxglove's well-known protobuf schemas, so that a viewer shows it with no skycell
code: the Rerun viewer's own MCAP loader turns `foxglove.PointCloud` into Points3D and
`foxglove.PosesInFrame` into InstancePoses3D, and Foxglove draws both in its 3D panel.

Per world record three messages (protocol/recording.py names the channels): the users as a
point cloud on the ground (x, y, 0, serving UAV), the UAVs as a point cloud at their altitude
(x, y, h, id, score, alive) and the UAVs' poses. They are built in the writer process from the
same world buffers as /world, a chunk at a time: the hub's thread never sees them.
Descriptors come from the `foxglove-schemas-protobuf` package (precompiled classes), so the
schema bytes in the file are Foxglove's own.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from google.protobuf import descriptor_pb2

from skycell.protocol.recording import (
    VIZ_CHANNELS,
    VIZ_FRAME,
    VIZ_POSES,
    VIZ_UAV_FIELDS,
    VIZ_UAVS,
    VIZ_USER_FIELDS,
    VIZ_USERS,
)

_CLASSES = {"foxglove.PointCloud": PointCloud, "foxglove.PosesInFrame": PosesInFrame}


def file_descriptor_set(cls: type) -> bytes:
    """The serialized FileDescriptorSet of a protobuf class: its .proto file and every file it
    imports, dependencies first (what MCAP's `protobuf` schema encoding asks for)."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: Any) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(cls.DESCRIPTOR.file)
    return fds.SerializeToString()


def schemas() -> dict[str, tuple[str, bytes]]:
    """topic -> (schema name, FileDescriptorSet bytes) of every /viz channel."""
    return {
        topic: (name, file_descriptor_set(_CLASSES[name])) for topic, name in VIZ_CHANNELS.items()
    }


def _cloud(names: tuple[str, ...]) -> PointCloud:
    """A PointCloud template: float32 fields `names` packed in order, identity pose."""
    m = PointCloud(frame_id=VIZ_FRAME, point_stride=4 * len(names))
    m.pose.orientation.w = 1.0
    for i, name in enumerate(names):
        m.fields.add(name=name, offset=4 * i, type=PackedElementField.FLOAT32)
    return m


class VizBuilder:
    """The /viz messages of a chunk's world records. Templates are built once; a record costs
    a copy of its template, the points' bytes and one serialisation."""

    def __init__(self) -> None:
        self._users = _cloud(VIZ_USER_FIELDS)
        self._uavs = _cloud(VIZ_UAV_FIELDS)

    def build(
        self,
        pub_ns: np.ndarray,
        pos: np.ndarray,
        alive: np.ndarray,
        score: np.ndarray,
        user_pos: np.ndarray,
        serving: np.ndarray,
    ) -> dict[str, list[bytes]]:
        """topic -> one payload per record. pos (k, U, 3), alive/score (k, U), user_pos
        (k, N, 2), serving (k, N); pub_ns (k,) the records' sim times (ns)."""
        k, u = alive.shape
        n = serving.shape[1]
        users = np.zeros((k, n, len(VIZ_USER_FIELDS)), dtype="<f4")
        users[:, :, :2] = user_pos
        users[:, :, 3] = serving
        uavs = np.empty((k, u, len(VIZ_UAV_FIELDS)), dtype="<f4")
        uavs[:, :, :3] = pos
        uavs[:, :, 3] = np.arange(u)
        uavs[:, :, 4] = score
        uavs[:, :, 5] = alive
        out: dict[str, list[bytes]] = {VIZ_USERS: [], VIZ_UAVS: [], VIZ_POSES: []}
        pos64 = pos.astype(np.float64).tolist()
        for i, ns in enumerate(pub_ns.tolist()):
            for topic, template, pts in (
                (VIZ_USERS, self._users, users[i]),
                (VIZ_UAVS, self._uavs, uavs[i]),
            ):
                m = PointCloud()
                m.CopyFrom(template)
                m.timestamp.FromNanoseconds(ns)
                m.data = pts.tobytes()
                out[topic].append(m.SerializeToString())
            poses = PosesInFrame(frame_id=VIZ_FRAME)
            poses.timestamp.FromNanoseconds(ns)
            for x, y, z in pos64[i]:
                p: Pose = poses.poses.add()
                p.position.x, p.position.y, p.position.z = x, y, z
                p.orientation.w = 1.0
            out[VIZ_POSES].append(poses.SerializeToString())
        return out
