"""Scoring particles against a rotation codebook: crop → encode → compare (docs/algorithm.md §5, §12).

One :class:`ScoreJob` is one object in one frame: N translation particles (camera frame, metres). For every
particle the scorer crops its RoI (:mod:`rbpose.gpu_worker.crops`), encodes it with the object's auto-encoder
and computes the cosine similarities ``S_ij = cos(e_i, c_j)`` against all M codebook codes, then returns what
the filter needs (:class:`ScoreResult`): the similarities on the job's support set of rotation indices, a
global top-k per particle and the best similarity per particle.

Batching: :meth:`Scorer.score` takes a list of jobs (several tracks, objects, cameras), crops each job in its
own frame, then runs **one encoder call and one similarity matmul per object** over the particles of all that
object's jobs. Results are returned per job, in the order given.

Batch invariance: matrix products on CPU (MKL/oneDNN) and GPU (cuBLAS/cuDNN) pick kernels by shape, so a
particle's code can change in the last bits with the batch it is encoded in (measured here: fully connected
layers and the codebook matmul differ by ~1e-6 between batch sizes, convolutions do not). With
``batch_invariant=True`` (default) every result is bit-identical whatever the batch composition:

- the encoder's convolutions run unpadded on chunks of ``chunk_rois`` rows and its fully connected head on
  chunks zero-padded to ``chunk_rois`` rows (an encoder invariant by itself, int8 on ONNX Runtime, runs whole);
- the codebook comparison on the CPU is **exact**: codes and codebook are rounded to integers at the scale of
  :func:`exact_code_scale` (a step of 1 / 4049 for D = 128, so cosines move by ~1e-4 RMS, below the float16 step
  of the results near 1) and held as float32, where every partial sum of their products is an integer below
  2^24 and so exact in any summation order: one unpadded matmul for the whole batch, a 1-particle request
  costs one row (docs/algorithm.md §12). On CUDA (float16 codes) the matmul runs on zero-padded chunks.

``batch_invariant=False`` makes one call per object, unquantised (results then agree to ~1e-6 in float32 and
~1e-2 in bfloat16).

Precision: codes are held on the encoder's device, float32 on CPU (bf16 matmul output would quantise cosines
to ~0.004, 8× coarser than the float16 results) and float16 on CUDA (tensor cores; codebooks are stored as
float16 anyway). Crops: ``cv2`` on CPU, ``grid_sample`` on CUDA (each frame is uploaded once per call).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from rbpose.gpu_worker.crops import CropGeometry, CropMethod, crop_rois, roi_centres_and_sides

__all__ = [
    "UnknownObjectError",
    "EncoderLike",
    "CodebookLike",
    "ScoreJob",
    "ScoreResult",
    "ObjectScorer",
    "Scorer",
    "default_chunk_rois",
    "exact_code_scale",
]

EXACT_FLOAT32_INTEGER = 2**24  # every integer of magnitude up to this is exact in float32
MAX_CODE_NORM = 1.01  # codes are unit rows; stored float16 codebooks deviate by ~1e-3


class UnknownObjectError(KeyError):
    """A job names an object the scorer holds no model for; the message lists the loaded objects."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else "unknown object"


class EncoderLike(Protocol):
    """The encoder contract (``rbpose.aae.model.Encoder``): uint8 (B, S, S, 3) → (B, D) float32 unit rows."""

    input_size: int
    device: torch.device

    def encode(self, crops: np.ndarray | torch.Tensor) -> torch.Tensor: ...


class CodebookLike(Protocol):
    """What the scorer reads from a ``rbpose.aae.codebook.RotationCodebook``."""

    object_name: str
    codes: np.ndarray
    crop_side_px: float
    d_render_m: float
    f_ref_px: float
    input_size: int


def default_chunk_rois(device: torch.device) -> int:
    """Rows per fixed-shape encoder / matmul call in batch-invariant mode: 50 on CPU, 200 on CUDA.

    Particle counts are usually multiples of 50 (100, 200, 300), so little is padded; on 1 CPU thread
    (fast profile, bf16) chunks of 50 cost 9.8 ms for 100 RoIs against 9.4 ms in one call, and 81 ms against
    177 ms for 800 RoIs (smaller working set); chunks of 32 would cost 18.7 ms for 100 RoIs.
    """
    return 200 if device.type == "cuda" else 50


def exact_code_scale(dim: int, max_norm: float = MAX_CODE_NORM) -> float:
    """Scale s at which codes (rows of norm ≤ ``max_norm``, D = ``dim``) rounded to integers have exact dot
    products in float32, whatever the summation order.

    A rounded row q = round(s·x) has |q| ≤ s·|x| + √D / 2, so by Cauchy–Schwarz every partial sum of Σ q_i r_i
    (any subset of the products, which is all a BLAS kernel ever adds) is an integer of magnitude ≤
    (s·max_norm + √D / 2)² ≤ 2^24, exactly representable: s = ⌊(2^12 − √D / 2) / max_norm⌋ (4049 for D = 128).
    """
    return float(np.floor((np.sqrt(EXACT_FLOAT32_INTEGER) - 0.5 * np.sqrt(dim)) / max_norm))


@dataclass
class ScoreJob:
    """One object in one frame.

    object_name: which object's encoder and codebook to use.
    image: (H, W, 3) uint8 RGB, numpy or a torch tensor (e.g. already on the GPU, uploaded once per frame;
        jobs sharing the same image object share the upload).
    K: (3, 3) camera matrix of ``image`` (px).
    translations: (N, 3) particle translations, camera frame, metres, z > 0 (float32; any float accepted):
        positions of the codebook's reference point (``RotationCodebook.center_m``), not the mesh origin.
    support: (S,) int32 codebook indices whose similarities are returned for every particle, or None (S = 0).
    top_k: number k of global best codebook entries per particle to return (0 for none).
    """

    object_name: str
    image: np.ndarray | torch.Tensor
    K: np.ndarray
    translations: np.ndarray
    support: np.ndarray | None = None
    top_k: int = 0


@dataclass
class ScoreResult:
    """Similarities of one job's N particles; consumed by the filter core (docs/CONTRACTS.md).

    support_sims: (N, S) float16 cosine similarities on the job's support indices.
    top_idx: (N, k) int32 global top-k codebook indices per particle, best first.
    top_sims: (N, k) float16 their similarities.
    best: (N,) float32 best similarity over the whole codebook per particle.
    timings: ms — ``crop`` (this job's crops), ``encode`` and ``compare`` (the whole per-object batch call
        this job was part of, shared with the other jobs of that object), ``total`` (the whole
        :meth:`Scorer.score` call).
    batch_rois: number of RoIs in the per-object encoder batch this job was part of.
    """

    support_sims: np.ndarray
    top_idx: np.ndarray
    top_sims: np.ndarray
    best: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    batch_rois: int = 0


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class ObjectScorer:
    """The encoder and the codebook codes (on the encoder's device) of one object.

    encoder: an ``rbpose.aae.model.Encoder`` (or anything with ``encode``, ``input_size``, ``device``).
    codebook: a ``RotationCodebook`` (or anything with ``object_name``, ``codes`` (M, D), crop geometry).
    code_dtype: precision of the codes / similarity matmul; None: float32 on CPU, float16 on CUDA.
    crop_method: ``"auto"`` (cv2 on CPU, grid_sample on CUDA), ``"cv2"`` or ``"grid_sample"``.
    batch_invariant / chunk_rois: see the module docstring; ``chunk_rois`` None picks
        :func:`default_chunk_rois`.
    """

    def __init__(
        self,
        encoder: EncoderLike,
        codebook: CodebookLike,
        *,
        code_dtype: torch.dtype | None = None,
        crop_method: CropMethod = "auto",
        batch_invariant: bool = True,
        chunk_rois: int | None = None,
    ) -> None:
        self.name = str(codebook.object_name)
        self.spacing_deg = float(getattr(codebook, "spacing_deg", 10.0))  # the grid the depth views follow
        self.encoder = encoder
        self.geometry = CropGeometry.of(codebook)
        if int(encoder.input_size) != self.geometry.input_size:
            raise ValueError(
                f"{self.name}: encoder input_size {encoder.input_size} differs from the codebook's "
                f"input_size {self.geometry.input_size}"
            )
        codes = np.asarray(codebook.codes)
        if codes.ndim != 2 or codes.shape[0] == 0:
            raise ValueError(f"{self.name}: codebook codes must be (M, D) with M > 0, got {codes.shape}")
        if not np.all(np.isfinite(codes.astype(np.float32))):
            raise ValueError(f"{self.name}: codebook codes contain NaN or infinite values")
        self.device = torch.device(encoder.device)
        if code_dtype is None:
            code_dtype = torch.float16 if self.device.type == "cuda" else torch.float32
        self.code_dtype = code_dtype
        self.batch_invariant = bool(batch_invariant)
        codes32 = codes.astype(np.float32)
        # Exact integer comparison (module docstring): CPU float32, batch invariant, codes of bounded norm.
        self.exact_scale: float | None = None
        if (self.batch_invariant and self.device.type == "cpu" and code_dtype == torch.float32
                and float(np.linalg.norm(codes32, axis=1).max()) <= MAX_CODE_NORM):
            self.exact_scale = exact_code_scale(codes.shape[1])
            codes32 = np.round(codes32 * np.float32(self.exact_scale))
        # (D, M) so the similarity is one (B, D) @ (D, M) product.
        self.codes_t = torch.as_tensor(codes32).to(self.device, code_dtype).T.contiguous()
        if crop_method == "auto":
            crop_method = "grid_sample" if self.device.type == "cuda" else "cv2"
        if crop_method not in ("cv2", "grid_sample"):
            raise ValueError(f"crop_method must be 'auto', 'cv2' or 'grid_sample', got {crop_method!r}")
        self.crop_method: CropMethod = crop_method
        self.chunk_rois = int(chunk_rois) if chunk_rois is not None else default_chunk_rois(self.device)
        if self.chunk_rois <= 0:
            raise ValueError(f"chunk_rois must be positive, got {chunk_rois}")

    @property
    def num_codes(self) -> int:
        """Codebook size M."""
        return int(self.codes_t.shape[1])

    @property
    def code_dim(self) -> int:
        """Code dimension D."""
        return int(self.codes_t.shape[0])

    def __repr__(self) -> str:
        return (
            f"ObjectScorer({self.name!r}, M={self.num_codes}, D={self.code_dim}, device={self.device}, "
            f"codes={self.code_dtype}, crop={self.crop_method}, batch_invariant={self.batch_invariant})"
        )

    # -- validation ---------------------------------------------------------------------------------------
    def validate(self, job: ScoreJob) -> None:
        """Raise ValueError naming the problem unless ``job`` is well-formed for this object."""
        where = f"score job for {self.name!r}"
        image = job.image
        if isinstance(image, np.ndarray):
            shape, ok_dtype = image.shape, image.dtype == np.uint8
        elif isinstance(image, torch.Tensor):
            shape, ok_dtype = tuple(image.shape), image.dtype == torch.uint8
        else:
            raise ValueError(
                f"{where}: image must be a numpy array or torch tensor, got {type(image).__name__}"
            )
        if len(shape) != 3 or shape[2] != 3 or not ok_dtype:
            raise ValueError(f"{where}: image must be (H, W, 3) uint8 RGB, got shape {tuple(shape)}")
        try:
            roi_centres_and_sides(job.K, job.translations, self.geometry)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
        if job.support is not None:
            s = np.asarray(job.support)
            if s.ndim != 1 or not (np.issubdtype(s.dtype, np.integer) or s.size == 0):
                raise ValueError(f"{where}: support must be (S,) integer indices, got {s.shape} {s.dtype}")
            if s.size and (s.min() < 0 or s.max() >= self.num_codes):
                raise ValueError(
                    f"{where}: support indices must lie in [0, {self.num_codes}), got [{s.min()}, {s.max()}]"
                )
        k = job.top_k
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= self.num_codes:
            raise ValueError(f"{where}: top_k must be an integer in [0, {self.num_codes}], got {k!r}")

    # -- stages ------------------------------------------------------------------------------------------
    def crop(self, image: np.ndarray | torch.Tensor, K: np.ndarray, translations: np.ndarray):
        """RoI crops (N, S, S, 3) uint8 with this object's geometry and crop method.

        cv2 needs a host image (a device tensor is copied back); grid_sample runs on ``image``'s device.
        """
        if self.crop_method == "cv2" and isinstance(image, torch.Tensor):
            image = image.cpu().numpy()
        return crop_rois(image, K, translations, self.geometry, method=self.crop_method)

    def encode(self, crops: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Codes (B, D) float32 unit rows on ``self.device`` of crops (B, S, S, 3) uint8.

        Batch invariant: the convolutions (most of the work) run on chunks of ``chunk_rois`` rows without
        padding — their per-row results do not depend on the batch size (measured, and tested bit for bit) —
        and only the fully connected head, whose kernels do, runs on chunks zero-padded to ``chunk_rois`` rows
        (cheap). So a 1-RoI job costs one RoI of convolution, not a whole chunk. An encoder that is batch
        invariant by itself (``encoder.batch_invariant``: int8 on ONNX Runtime) encodes the batch in one call.
        """
        n = int(crops.shape[0])
        if not self.batch_invariant or n == 0 or getattr(self.encoder, "batch_invariant", False):
            return self.encoder.encode(crops)  # an encoder invariant by itself (int8 on ONNX Runtime) runs whole
        C = self.chunk_rois
        feats = torch.cat([self.encoder.features(crops[start : start + C]) for start in range(0, n, C)])
        out = []
        for start in range(0, n, C):
            chunk = feats[start : start + C]
            m = int(chunk.shape[0])
            if m < C:  # zero-pad so every call of the head has the same shape (hence the same kernels)
                chunk = torch.cat([chunk, chunk.new_zeros((C - m, chunk.shape[1]))])
            out.append(self.encoder.head(chunk)[:m])
        return torch.cat(out)

    def similarities(self, codes: torch.Tensor) -> torch.Tensor:
        """Cosine similarities (B, M) (``code_dtype``) of unit codes (B, D) against the codebook."""
        e = codes.to(self.device, self.code_dtype)
        n = int(e.shape[0])
        if self.exact_scale is not None:  # integer-valued float32: exact in any order, one unpadded call
            s = self.exact_scale
            norms = torch.linalg.vector_norm(e, dim=1, keepdim=True)
            e = e * torch.clamp(MAX_CODE_NORM / torch.clamp(norms, min=1e-12), max=1.0)  # unit rows: unchanged
            sims = torch.round(e * s) @ self.codes_t
            # the rounding can lift a cosine of ~1 past 1 by ~1e-4: clamped, so a reply stays a valid cosine
            return sims.mul_(1.0 / (s * s)).clamp_(-1.0, 1.0)
        if not self.batch_invariant or n == 0:
            return e @ self.codes_t
        C = self.chunk_rois
        out = torch.empty((n, self.num_codes), dtype=self.code_dtype, device=self.device)
        for start in range(0, n, C):
            chunk = e[start : start + C]
            m = int(chunk.shape[0])
            if m < C:
                chunk = torch.cat([chunk, chunk.new_zeros((C - m, chunk.shape[1]))])
            out[start : start + m] = (chunk @ self.codes_t)[:m]
        return out

    def _crop_jobs(self, jobs: Sequence[ScoreJob], frames: dict) -> tuple[np.ndarray | torch.Tensor, list[int],
                                                                          list[float]]:
        """Every job's RoI crops, concatenated (B, S, S, 3) uint8; rows per job; crop time per job (ms)."""
        crops_list = []
        crop_ms = []
        for job in jobs:
            t0 = time.perf_counter()
            image = job.image
            if self.crop_method == "grid_sample":
                if isinstance(image, np.ndarray):
                    key = (id(image), str(self.device))
                    if key not in frames:
                        frames[key] = torch.from_numpy(np.ascontiguousarray(image)).to(self.device)
                    image = frames[key]
                elif image.device != self.device:
                    image = image.to(self.device)
            crops = self.crop(image, job.K, job.translations)
            _sync(self.device)
            crops_list.append(crops)
            crop_ms.append(_ms(t0))
        counts = [int(c.shape[0]) for c in crops_list]
        if all(isinstance(c, np.ndarray) for c in crops_list):
            crops_all = np.concatenate(crops_list) if len(crops_list) > 1 else crops_list[0]
        else:
            crops_all = torch.cat([torch.as_tensor(c).to(self.device) for c in crops_list])
        return crops_all, counts, crop_ms

    def _top_k(self, sims: torch.Tensor, jobs: Sequence[ScoreJob], counts: list[int],
               offsets: np.ndarray) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Per job: (top-k similarities (n, k) float16, indices (n, k) int32). Rows of jobs with the same k share
        one top-k call (per-row ops: batch-invariant)."""
        by_k: dict[int, list[int]] = {}
        for j, job in enumerate(jobs):
            by_k.setdefault(int(job.top_k), []).append(j)
        tops: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for k, members in by_k.items():
            n_rows = sum(counts[j] for j in members)
            if k == 0 or n_rows == 0:
                vals = np.zeros((n_rows, k), np.float16)
                idx = np.zeros((n_rows, k), np.int32)
            else:
                if members == list(range(members[0], members[-1] + 1)):  # contiguous rows: a view
                    group = sims[int(offsets[members[0]]) : int(offsets[members[-1] + 1])]
                else:
                    rows = np.concatenate([np.arange(offsets[j], offsets[j + 1]) for j in members])
                    group = sims.index_select(0, torch.as_tensor(rows, device=self.device))
                v, i = torch.topk(group, k, dim=1, largest=True, sorted=True)
                vals = v.to(torch.float16).cpu().numpy()
                idx = i.to(torch.int32).cpu().numpy()
            start = 0
            for j in members:
                tops[j] = (vals[start : start + counts[j]], idx[start : start + counts[j]])
                start += counts[j]
        return tops

    def score(self, jobs: Sequence[ScoreJob], frames: dict | None = None) -> list[ScoreResult]:
        """Score jobs of this object: crop each, one encoder call and one matmul for all, split per job.

        ``frames`` caches device copies of numpy images by ``(id, device)`` across jobs (filled in here).
        The caller validates the jobs (:meth:`validate`).
        """
        crops_all, counts, crop_ms = self._crop_jobs(jobs, {} if frames is None else frames)
        total = sum(counts)

        t0 = time.perf_counter()
        codes = self.encode(crops_all)
        _sync(self.device)
        encode_ms = _ms(t0)

        t0 = time.perf_counter()
        sims = self.similarities(codes)  # (total, M)
        best_all = sims.amax(dim=1).float().cpu().numpy() if total else np.zeros(0, np.float32)
        results = []
        offsets = np.concatenate([[0], np.cumsum(counts)])
        tops = self._top_k(sims, jobs, counts, offsets)
        for j, job in enumerate(jobs):
            rows = slice(int(offsets[j]), int(offsets[j + 1]))
            if job.support is None or len(job.support) == 0:
                support_sims = np.zeros((counts[j], 0), np.float16)
            else:
                sup_np = np.ascontiguousarray(job.support, dtype=np.int64)
                if len(sup_np) == self.num_codes and np.array_equal(sup_np, np.arange(self.num_codes)):
                    support_sims = sims[rows].to(torch.float16).cpu().numpy()  # all rotations: no gather
                else:
                    sup = torch.as_tensor(sup_np, device=self.device)
                    support_sims = sims[rows].index_select(1, sup).to(torch.float16).cpu().numpy()
            top_sims, top_idx = tops[j]
            results.append(
                ScoreResult(
                    support_sims=support_sims,
                    top_idx=np.ascontiguousarray(top_idx),
                    top_sims=np.ascontiguousarray(top_sims),
                    best=best_all[rows].astype(np.float32, copy=True),
                    timings={"crop": crop_ms[j], "encode": encode_ms},
                    batch_rois=total,
                )
            )
        compare_ms = _ms(t0)
        for r in results:
            r.timings["compare"] = compare_ms
        return results


class Scorer:
    """Scores batches of jobs for several objects (one :class:`ObjectScorer` per object name)."""

    def __init__(self, objects: Iterable[ObjectScorer] | Mapping[str, ObjectScorer]) -> None:
        items = objects.values() if isinstance(objects, Mapping) else objects
        self.objects: dict[str, ObjectScorer] = {}
        for obj in items:
            if obj.name in self.objects:
                raise ValueError(f"two models for the object {obj.name!r}")
            self.objects[obj.name] = obj
        self.folders: dict[str, Path] = {}  # {object name: model folder} when loaded from folders (refinement)

    @classmethod
    def from_model_folders(
        cls,
        paths: Iterable[str | os.PathLike],
        device: str | torch.device | None = None,
        **kwargs,
    ) -> Scorer:
        """Load ``encoder.pt`` + codebook of each model folder (``models/<object>/``) onto ``device``.

        device None: ``rbpose.aae.model.select_device`` (CUDA if present, else CPU bf16 with AMX / fp32).
        Keyword arguments go to :class:`ObjectScorer`. Missing or corrupt files raise
        ``rbpose.aae.codebook.ModelFolderError`` (a ValueError) naming the file.
        """
        from rbpose.aae.codebook_build import ensure_codebook
        from rbpose.aae.model import load_encoder

        objects = []
        paths = list(paths)
        for path in paths:
            encoder = load_encoder(path, device=device)
            codebook = ensure_codebook(path, device=device)  # built once when the folder ships none
            if codebook.encoder_sha256 != encoder.sha256:
                raise ValueError(
                    f"{path}: the codebook was built with encoder {codebook.encoder_sha256[:12]}… but "
                    f"encoder.pt is {encoder.sha256[:12]}…; rebuild the codebook"
                )
            objects.append(ObjectScorer(encoder, codebook, **kwargs))
        scorer = cls(objects)
        scorer.folders = {obj.name: Path(path) for obj, path in zip(objects, paths, strict=True)}
        return scorer

    @property
    def object_names(self) -> list[str]:
        """Names of the objects this scorer can score."""
        return sorted(self.objects)

    def __getitem__(self, name: str) -> ObjectScorer:
        try:
            return self.objects[name]
        except KeyError:
            raise UnknownObjectError(
                f"no model loaded for object {name!r}; loaded: {', '.join(self.object_names) or 'none'}"
            ) from None

    def __contains__(self, name: object) -> bool:
        return name in self.objects

    def validate(self, job: ScoreJob) -> None:
        """Raise :class:`UnknownObjectError` or ValueError naming the problem unless ``job`` can be scored.

        A batcher can call this per job on arrival, so one bad request fails alone.
        """
        if not isinstance(job, ScoreJob):
            raise ValueError(f"expected a ScoreJob, got {type(job).__name__}")
        self[job.object_name].validate(job)

    def score(self, jobs: Sequence[ScoreJob]) -> list[ScoreResult]:
        """Score a batch of jobs; returns one :class:`ScoreResult` per job, in order.

        All jobs are validated first (nothing is computed if one is bad). Jobs of the same object are encoded
        in one encoder call and compared in one matmul; numpy frames shared by several jobs are uploaded to
        the device once.
        """
        t_start = time.perf_counter()
        for job in jobs:
            self.validate(job)
        by_object: dict[str, list[int]] = {}
        for j, job in enumerate(jobs):
            by_object.setdefault(job.object_name, []).append(j)
        results: list[ScoreResult | None] = [None] * len(jobs)
        frames: dict[tuple[int, str], torch.Tensor] = {}
        for name, members in by_object.items():
            for j, result in zip(members, self[name].score([jobs[j] for j in members], frames), strict=True):
                results[j] = result
        total_ms = _ms(t_start)
        for r in results:
            r.timings["total"] = total_ms
        return results  # type: ignore[return-value]
