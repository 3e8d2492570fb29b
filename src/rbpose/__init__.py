"""rbpose: real-time 6D object pose tracking (PoseRBPF) as a Zenoh service.

Subpackages, from the bottom layer up (``docs/architecture.md``): ``proto`` (wire protocol), ``common``
(geometry, configuration, bus plumbing, paths), ``scene`` (where frames come from), ``aae`` (the encoder and
its codebook), ``gpu_worker`` (where RoIs are cropped and encoded), ``filter_worker`` (where the filter runs and
poses leave), ``evaluation``, ``client`` and ``services`` (the ``rbpose`` command).
"""

__version__ = "0.1.0"
