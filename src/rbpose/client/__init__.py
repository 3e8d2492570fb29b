"""rbpose.client — use rbpose from your own Python code (no torch or pyrender needed).

- :class:`CameraClient` publishes frames (numpy RGB, optional depth, intrinsics, capture stamps).
- :class:`TrackerClient` starts / stops / resets tracks, lists live workers and tracks, and iterates over
  :class:`~rbpose.proto.PoseEstimate` s (blocking iterator, callback or asyncio).

Both connect with the same settings as the services (:mod:`rbpose.common.config`): peer on loopback by
default, a router's client in deployments. :class:`NotReachableError` says, after a timeout, that no GPU
worker or filter worker is up (``TrackerClient.wait_ready``) or that no filter took a track up
(``TrackerClient.wait_track``). Runnable examples: ``examples/*.py``.
"""

from rbpose.proto import PoseEstimate

from .camera import CameraClient, check_intrinsics
from .tracker import NotReachableError, PoseSubscription, TrackerClient

__all__ = ["CameraClient", "TrackerClient", "PoseSubscription", "NotReachableError", "PoseEstimate", "check_intrinsics"]
