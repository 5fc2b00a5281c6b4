"""Build ROS 2 Humble messages (rosbags typestore objects) from simulator arrays."""

from __future__ import annotations

from typing import Any

import numpy as np

from ctl_data.sim.camera import CameraSpec, quaternion_from_matrix


class MessageFactory:
    """Message constructors bound to one typestore's types."""

    def __init__(self, types: dict[str, Any]) -> None:
        self.t = types

    def time(self, ns: int) -> Any:
        return self.t["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000),
                                                     nanosec=int(ns % 1_000_000_000))

    def header(self, ns: int, frame: str) -> Any:
        return self.t["std_msgs/msg/Header"](stamp=self.time(ns), frame_id=frame)

    def vec3(self, x: float, y: float, z: float) -> Any:
        return self.t["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))

    def point(self, x: float, y: float, z: float) -> Any:
        return self.t["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z))

    def quat(self, q: tuple[float, float, float, float]) -> Any:
        return self.t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])

    def pose(self, m: np.ndarray) -> Any:
        q = quaternion_from_matrix(m[:3, :3])
        return self.t["geometry_msgs/msg/Pose"](position=self.point(*m[:3, 3]),
                                                orientation=self.quat(q))

    def odometry(self, ns: int, frame: str, child: str, m: np.ndarray, twist: tuple[float, ...],
                 pose_var: tuple[float, ...], twist_var: tuple[float, ...]) -> Any:
        t = self.t
        pc = np.diag(np.asarray(pose_var, np.float64)).reshape(-1)
        tc = np.diag(np.asarray(twist_var, np.float64)).reshape(-1)
        return t["nav_msgs/msg/Odometry"](
            header=self.header(ns, frame), child_frame_id=child,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(m), covariance=pc),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](linear=self.vec3(*twist[:3]),
                                                   angular=self.vec3(*twist[3:])),
                covariance=tc),
        )

    def twist(self, v: float, w: float) -> Any:
        return self.t["geometry_msgs/msg/Twist"](linear=self.vec3(v, 0, 0),
                                                 angular=self.vec3(0, 0, w))

    def vector3_stamped(self, ns: int, frame: str, x: float, y: float, z: float) -> Any:
        return self.t["geometry_msgs/msg/Vector3Stamped"](header=self.header(ns, frame),
                                                          vector=self.vec3(x, y, z))

    def pose_stamped(self, ns: int, frame: str, m: np.ndarray) -> Any:
        return self.t["geometry_msgs/msg/PoseStamped"](header=self.header(ns, frame),
                                                       pose=self.pose(m))

    def string(self, text: str) -> Any:
        return self.t["std_msgs/msg/String"](data=text)

    def tf_static(self, ns: int, parent: str, child: str, m: np.ndarray) -> Any:
        t = self.t
        tr = t["geometry_msgs/msg/Transform"](
            translation=self.vec3(*m[:3, 3]), rotation=self.quat(quaternion_from_matrix(m[:3, :3])))
        ts = t["geometry_msgs/msg/TransformStamped"](header=self.header(ns, parent),
                                                     child_frame_id=child, transform=tr)
        return t["tf2_msgs/msg/TFMessage"](transforms=[ts])

    def camera_info(self, ns: int, frame: str, spec: CameraSpec) -> Any:
        k = spec.k
        p = np.zeros((3, 4))
        p[:, :3] = k
        roi = self.t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                         width=0, do_rectify=False)
        return self.t["sensor_msgs/msg/CameraInfo"](
            header=self.header(ns, frame), height=spec.height, width=spec.width,
            distortion_model="plumb_bob", d=np.zeros(5), k=k.reshape(-1).astype(np.float64),
            r=np.eye(3).reshape(-1), p=p.reshape(-1), binning_x=0, binning_y=0, roi=roi,
        )

    def compressed_image(self, ns: int, frame: str, jpeg: bytes) -> Any:
        return self.t["sensor_msgs/msg/CompressedImage"](
            header=self.header(ns, frame), format="rgb8; jpeg compressed bgr8",
            data=np.frombuffer(jpeg, np.uint8))

    def pointcloud2(self, ns: int, frame: str, xyz: np.ndarray, rgb: np.ndarray) -> Any:
        """Unorganised cloud with float32 x, y, z, rgb (rgb = float32 bits of 0x00RRGGBB)."""
        t = self.t
        n = len(xyz)
        packed = ((rgb[:, 0].astype(np.uint32) << 16) | (rgb[:, 1].astype(np.uint32) << 8)
                  | rgb[:, 2].astype(np.uint32))
        arr = np.empty((n, 4), np.float32)
        arr[:, :3] = xyz
        arr[:, 3] = packed.view(np.float32)
        fields = [t["sensor_msgs/msg/PointField"](name=nm, offset=4 * i, datatype=7, count=1)
                  for i, nm in enumerate(("x", "y", "z", "rgb"))]
        return t["sensor_msgs/msg/PointCloud2"](
            header=self.header(ns, frame), height=1, width=n, fields=fields, is_bigendian=False,
            point_step=16, row_step=16 * n, data=arr.reshape(-1).view(np.uint8), is_dense=True)
