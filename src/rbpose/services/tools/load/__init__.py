"""``rbpose load``: a load test. C synthetic cameras × O objects each (C×O tracks) against a deployment, for a
set time, reported as one JSON object on stdout (and ``--json-out FILE``).

Load: ``C`` camera processes (``rbpose camera --source synthetic --loop`` over a short prerendered sequence of
``O`` shipped objects, cycled when ``O`` exceeds the number of shipped models) and one track per object, started
from the camera's first-frame ground-truth pose. The deployment (a GPU worker and ``--filters K`` filter
workers) is started here (``--spawn``, the default when no connection flag is given) or is the running one the
connection flags reach. Cameras wait for this command's ``alive/launcher/<id>`` token, declared once every
track is hosted, so tracking starts with the first frame.

Measured over ``--duration`` s after the tracks' first poses and a ``--warmup``: per track the pose rate
(all poses and measured ones, i.e. not ``stale``), latency p50 / p99 / max (``PoseEstimate.latency_ms["total"]``
= frame published -> pose published), frames the camera published vs frames that got a pose (skipped frames),
poses by status; per camera its achieved frame rate; per GPU worker its ``WorkerStatus`` (RoIs/s, batch sizes,
queue depth); per process CPU (% of one core) and resident memory (psutil, 1 Hz).

Soak: a run of two or more ``--stability-period`` s (default 60; e.g. ``--duration 600``) also reports a
timeline per period and whether it was stable from the first period to the last (``stability``: resident
memory growth < 10 % per process, latency p99 not risen, GPU worker queue not grown; see
:func:`summarise_stability`).

``--sweep`` runs C×O configurations by growing track count (1×1, 1×2, 2×1, 1×3, 3×1, 1×4, 2×2, ...) until one
fails to hold ``--target-hz`` per track (within ``--rate-tolerance``) with p99 ≤ ``--max-p99-ms``, and reports
the largest that held. ``--particles-sweep 50,100,200`` repeats one configuration (the largest held after a
sweep) with each particle count (a per-track filter parameter, so one deployment serves every run).

By default the objects stand still: the looped sequence restarts every ``--frames`` frames, and a moving object
would jump back at each restart, so the filters would spend the test re-acquiring (global searches), which is
a different load. ``--translation-speed`` / ``--rotation-speed`` make them move.
"""

from .command import add_arguments, run
from .config import Criteria, LoadConfig, LoadError, object_cycle, resolve_object_names, sweep_shapes
from .recorder import PoseRecord, ProcessSampler, Recorder, local_rbpose_processes
from .runner import Deployment, first_poses, run_config
from .summary import summarise_processes, summarise_stability, summarise_tracks, summarise_workers, verdict

__all__ = [
    "Criteria", "Deployment", "LoadConfig", "LoadError", "PoseRecord", "ProcessSampler",
    "Recorder", "add_arguments", "first_poses", "local_rbpose_processes", "object_cycle", "resolve_object_names",
    "run", "run_config", "summarise_processes", "summarise_stability", "summarise_tracks", "summarise_workers",
    "sweep_shapes", "verdict",
]
