"""Scoring: crop → encode → compare, batched over jobs and objects, with real encoders (aae.EncoderNet).

Most tests use randomly initialised encoders built from ``rbpose.aae.model.EncoderNet`` (the real network,
untrained) and small codebooks built here; the last test uses the trained model ``models/006_mustard_bottle``
and the scene renderer when they exist.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from rbpose.aae.codebook import RotationCodebook
from rbpose.aae.model import Encoder, EncoderNet, get_profile, sha256_file
from rbpose.common.geometry import (
    allocentric_to_egocentric,
    normalize_quaternion,
    pose_matrix,
    quaternion_angle_deg,
    quaternion_to_matrix,
    uvz_to_translation,
)
from rbpose.gpu_worker.crops import crop_rois
from rbpose.gpu_worker.scorer import (
    ObjectScorer,
    ScoreJob,
    Scorer,
    ScoreResult,
    UnknownObjectError,
    exact_code_scale,
)

torch.set_num_threads(2)

REPO = Path(__file__).resolve().parents[2]
K = np.array([[612.0, 0.0, 318.5], [0.0, 608.0, 242.25], [0.0, 0.0, 1.0]])


def textured_image(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 3.0)
    cv2.circle(img, (300 + 10 * seed, 220), 70, (250, 200, 20), -1)
    return img


def translations(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    uvz = np.stack([rng.uniform(50, 590, n), rng.uniform(50, 430, n), rng.uniform(0.5, 1.5, n)], axis=1)
    return uvz_to_translation(uvz, K).astype(np.float32)


def make_encoder(seed: int, dtype: torch.dtype = torch.float32) -> Encoder:
    """The real fast-profile encoder network, randomly initialised (seeded), on the CPU."""
    torch.manual_seed(seed)
    return Encoder(EncoderNet(get_profile("fast")), torch.device("cpu"), dtype)


def make_codebook(name: str, codes: np.ndarray) -> RotationCodebook:
    """A small codebook with the given codes (M, D) and arbitrary rotations."""
    M = len(codes)
    rng = np.random.default_rng(M)
    codes = codes / np.linalg.norm(codes, axis=1, keepdims=True)
    return RotationCodebook(
        object_name=name,
        quaternions=normalize_quaternion(rng.normal(size=(M, 4))).astype(np.float32),
        codes=codes.astype(np.float16),
        neighbours=np.zeros((M, 1), np.int32),
        d_render_m=1.0,
        f_ref_px=700.0,
        crop_side_px=150.0,
        input_size=64,
        diameter_m=0.15,
        symmetry={"type": "none"},
        spacing_deg=10.0,
        encoder_sha256="0" * 64,
    )


def random_object(name: str, seed: int, M: int, dtype: torch.dtype, **kwargs) -> ObjectScorer:
    rng = np.random.default_rng(seed)
    return ObjectScorer(make_encoder(seed, dtype), make_codebook(name, rng.normal(size=(M, 128))), **kwargs)


def mixed_jobs() -> list[ScoreJob]:
    """Jobs of two objects, two frames (one shared by two jobs), various N, supports and k."""
    img_a, img_b = textured_image(0), textured_image(1)
    return [
        ScoreJob("bowl", img_a, K, translations(7, 1), None, 0),
        ScoreJob("mug", img_a, K, translations(120, 2), np.array([3, 1, 4, 1, 5], np.int32), 5),
        ScoreJob("bowl", img_b, K, translations(1, 3), np.arange(40, dtype=np.int32), 5),
        ScoreJob("bowl", img_b, K, translations(33, 4), np.array([0, 99], np.int32), 20),
        ScoreJob("mug", torch.from_numpy(img_b), K, translations(0, 5), np.array([2], np.int32), 3),
    ]


def assert_identical(a: ScoreResult, b: ScoreResult) -> None:
    for field in ("support_sims", "top_idx", "top_sims", "best"):
        x, y = getattr(a, field), getattr(b, field)
        assert x.dtype == y.dtype and x.shape == y.shape, field
        assert np.array_equal(x, y), f"{field} differs by {np.abs(x.astype(float) - y.astype(float)).max()}"


@pytest.fixture(scope="module")
def scorers() -> dict[torch.dtype, Scorer]:
    return {
        dt: Scorer([random_object("bowl", 1, 100, dt), random_object("mug", 2, 60, dt)])
        for dt in (torch.float32, torch.bfloat16)
    }


def test_a_crop_scores_one_against_its_own_code() -> None:
    """Codebook entry j = the code of the crop at t_j: scoring t_j must return j first with similarity 1,
    and support similarities must be the cosines against exactly the requested entries."""
    img = textured_image(2)
    t = translations(40, 7)
    encoder = make_encoder(3)
    codes = encoder.encode(crop_rois(img, K, t, make_codebook("x", np.ones((1, 128))))).numpy()
    obj = ObjectScorer(encoder, make_codebook("box", codes))
    support = np.array([5, 0, 39, 5], np.int32)
    (res,) = Scorer([obj]).score([ScoreJob("box", img, K, t, support, top_k=3)])
    assert np.array_equal(res.top_idx[:, 0], np.arange(40))
    assert res.best == pytest.approx(np.ones(40), abs=2e-3)  # codes are stored as float16
    stored = make_codebook("box", codes).codes.astype(np.float32)
    want = codes @ stored[support].T
    assert np.allclose(res.support_sims.astype(np.float32), want, atol=1e-3)
    assert np.all(np.diff(res.top_sims.astype(np.float32), axis=1) <= 0)  # best first
    assert res.best == pytest.approx(res.top_sims[:, 0].astype(np.float32), abs=1e-3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_batched_and_one_at_a_time_are_identical(scorers: dict, dtype: torch.dtype) -> None:
    scorer = scorers[dtype]
    jobs = mixed_jobs()
    together = scorer.score(jobs)
    for job, res in zip(jobs, together, strict=True):
        (alone,) = scorer.score([job])
        assert_identical(res, alone)
    # and in another order / grouping
    for job, res in zip(jobs[::-1], scorer.score(jobs[::-1]), strict=True):
        assert_identical(scorer.score([job])[0], res)


@pytest.mark.parametrize(
    ("dtype", "atol"), [(torch.float32, 1e-5), (torch.bfloat16, 3e-2)], ids=["fp32", "bf16"]
)
def test_without_batch_invariance_results_are_close(dtype: torch.dtype, atol: float) -> None:
    """One encoder call per object (no fixed-shape chunks): kernels depend on the batch size, so results
    differ in the last bits (fp32) or a few bf16 ulps; they stay close."""
    scorer = Scorer([random_object("bowl", 1, 100, dtype, batch_invariant=False)])
    jobs = [j for j in mixed_jobs() if j.object_name == "bowl"]
    for job, res in zip(jobs, scorer.score(jobs), strict=True):
        (alone,) = scorer.score([job])
        assert np.allclose(res.best, alone.best, atol=atol)
        a, b = res.support_sims.astype(np.float32), alone.support_sims.astype(np.float32)
        assert np.allclose(a, b, atol=atol)


def test_result_fields_follow_the_contract(scorers: dict) -> None:
    jobs = mixed_jobs()
    results = scorers[torch.float32].score(jobs)
    assert len(results) == len(jobs)
    for job, res in zip(jobs, results, strict=True):
        n = len(job.translations)
        s = 0 if job.support is None else len(job.support)
        assert res.support_sims.shape == (n, s) and res.support_sims.dtype == np.float16
        assert res.top_idx.shape == (n, job.top_k) and res.top_idx.dtype == np.int32
        assert res.top_sims.shape == (n, job.top_k) and res.top_sims.dtype == np.float16
        assert res.best.shape == (n,) and res.best.dtype == np.float32
        assert set(res.timings) == {"crop", "encode", "compare", "total"}
        assert all(v >= 0 for v in res.timings.values())
    # batch_rois counts the RoIs of the object's encoder call: bowl 7 + 1 + 33, mug 120 + 0
    assert [r.batch_rois for r in results] == [41, 120, 41, 41, 120]
    # the support entry repeated in a job gives the same column twice
    assert np.array_equal(results[1].support_sims[:, 1], results[1].support_sims[:, 3])
    assert np.all(results[1].top_sims[:, 0].astype(np.float32) >= results[1].support_sims.max(axis=1) - 1e-3)


def test_all_rotations_support_is_the_whole_similarity_row(scorers: dict) -> None:
    scorer = scorers[torch.float32]
    M = scorer["bowl"].num_codes
    (res,) = scorer.score([ScoreJob("bowl", textured_image(0), K, translations(9, 3), np.arange(M), top_k=7)])
    full = res.support_sims.astype(np.float32)
    assert full.shape == (9, M)
    assert np.allclose(full.max(axis=1), res.best, atol=1e-3)
    assert np.array_equal(np.sort(full, axis=1)[:, ::-1][:, :7], res.top_sims.astype(np.float32))
    assert np.array_equal(np.take_along_axis(full, res.top_idx.astype(np.int64), axis=1), res.top_sims)
    (sub,) = scorer.score([ScoreJob("bowl", textured_image(0), K, translations(9, 3), np.arange(M)[::-1])])
    assert np.array_equal(sub.support_sims, res.support_sims[:, ::-1])


def test_the_cpu_comparison_is_exact_whatever_the_rows_around_it() -> None:
    """The codebook product on integer-valued float32 codes: a row's similarities are the same bits alone,
    among 99 others, or in any position, and equal the exact (float64) product of the same integers; they
    differ from the unrounded cosines by less than the float16 step of the replies near 1 (4.9e-4)."""
    rng = np.random.default_rng(5)
    obj = random_object("bowl", 3, 2000, torch.float32)
    assert obj.exact_scale == exact_code_scale(128) == 4049.0
    e = rng.normal(size=(100, 128))
    e = torch.as_tensor(e / np.linalg.norm(e, axis=1, keepdims=True), dtype=torch.float32)
    together = obj.similarities(e).numpy()
    for i in (0, 37, 99):
        assert np.array_equal(obj.similarities(e[i : i + 1]).numpy()[0], together[i])
    assert np.array_equal(obj.similarities(e.flip(0)).numpy()[::-1], together)
    s = obj.exact_scale
    q = np.round(e.numpy().astype(np.float64) * s)
    exact = (q @ obj.codes_t.numpy().astype(np.float64)) / (s * s)
    assert np.abs(together - exact).max() < 1e-7  # only the final scaling rounds
    cosines = e.numpy() @ obj.codes_t.numpy() / s  # the codebook's own integers, unrounded queries
    assert np.abs(together - cosines).max() < 3e-3  # the bound of exact_code_scale's docstring
    assert np.sqrt(np.mean((together - cosines) ** 2)) < 1e-4


def test_codes_that_are_not_unit_rows_are_compared_unrounded() -> None:
    """A codebook whose rows are far from unit norm would overflow the exact integer range: the scorer then
    keeps the padded float32 product (still batch invariant)."""
    rng = np.random.default_rng(6)
    enc = make_encoder(4)
    cb = make_codebook("box", rng.normal(size=(30, 128)))
    cb.codes = (cb.codes.astype(np.float32) * 3).astype(np.float16)
    obj = ObjectScorer(enc, cb)
    assert obj.exact_scale is None
    e = torch.as_tensor(rng.normal(size=(3, 128)), dtype=torch.float32)
    assert np.array_equal(obj.similarities(e[1:2]).numpy()[0], obj.similarities(e).numpy()[1])
    assert np.allclose(obj.similarities(e).numpy(), e.numpy() @ cb.codes.astype(np.float32).T, atol=1e-4)


def test_encoder_and_codebook_sizes_must_match() -> None:
    enc = Encoder(EncoderNet(get_profile("fast")), torch.device("cpu"), torch.float32)
    cb = make_codebook("box", np.ones((4, 128)))
    cb.input_size = 128
    with pytest.raises(ValueError, match="input_size 64 differs from the codebook's input_size 128"):
        ObjectScorer(enc, cb)


def test_unknown_object_names_the_loaded_ones(scorers: dict) -> None:
    job = ScoreJob("banana", textured_image(0), K, translations(3, 0))
    with pytest.raises(UnknownObjectError, match="no model loaded for object 'banana'; loaded: bowl, mug"):
        scorers[torch.float32].score([job])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"translations": np.full((3, 3), np.nan, np.float32)}, "translations contain NaN"),
        ({"translations": np.array([[0.0, 0.0, -1.0]], np.float32)}, "z > 0 m"),
        ({"translations": np.zeros((3,), np.float32)}, r"shape \(N, 3\)"),
        ({"K": np.eye(2)}, r"K must be a \(3, 3\)"),
        ({"image": np.zeros((480, 640, 3), np.float32)}, r"image must be \(H, W, 3\) uint8"),
        ({"image": "frame.png"}, "image must be a numpy array or torch tensor"),
        ({"support": np.array([0, 100])}, r"support indices must lie in \[0, 100\)"),
        ({"support": np.array([-1])}, r"support indices must lie in \[0, 100\)"),
        ({"support": np.zeros((2, 2), np.int32)}, r"support must be \(S,\) integer"),
        ({"support": np.array([0.5])}, r"support must be \(S,\) integer"),
        ({"top_k": 101}, r"top_k must be an integer in \[0, 100\]"),
        ({"top_k": -1}, r"top_k must be an integer in \[0, 100\]"),
    ],
)
def test_bad_jobs_raise_clear_errors_before_any_work(scorers: dict, change: dict, message: str) -> None:
    good = ScoreJob("mug", textured_image(0), K, translations(3, 0))
    fields = {"object_name": "bowl", "image": textured_image(0), "K": K, "translations": translations(3, 0),
              "support": None, "top_k": 2}
    fields.update(change)
    with pytest.raises(ValueError, match=f"score job for 'bowl': .*{message}"):
        scorers[torch.float32].score([good, ScoreJob(**fields)])


def write_model_folder(folder: Path, name: str, seed: int) -> None:
    """A model folder in the contract's layout (model.json, encoder.pt, codebook.npz/json), untrained."""
    folder.mkdir(parents=True)
    torch.manual_seed(seed)
    net = EncoderNet(get_profile("fast"))
    torch.save(net.state_dict(), folder / "encoder.pt")
    digest = sha256_file(folder / "encoder.pt")
    p = get_profile("fast")
    meta = {"profile": "fast", "input_size": p.input_size, "code_dim": p.code_dim, "filters": list(p.filters),
            "encoder_sha256": digest, "object": name}
    (folder / "model.json").write_text(json.dumps(meta))
    cb = make_codebook(name, np.random.default_rng(seed).normal(size=(30, 128)))
    cb.encoder_sha256 = digest
    cb.save(folder)


def test_from_model_folders(tmp_path: Path) -> None:
    write_model_folder(tmp_path / "bowl", "bowl", 1)
    write_model_folder(tmp_path / "mug", "mug", 2)
    scorer = Scorer.from_model_folders([tmp_path / "bowl", tmp_path / "mug"], device="cpu")
    assert scorer.object_names == ["bowl", "mug"]
    assert scorer["mug"].num_codes == 30 and scorer["mug"].crop_method == "cv2"
    (res,) = scorer.score([ScoreJob("mug", textured_image(0), K, translations(4, 0), top_k=2)])
    assert res.top_idx.shape == (4, 2)
    # a codebook built with another encoder is refused
    cb = RotationCodebook.load(tmp_path / "bowl")
    cb.encoder_sha256 = "f" * 64
    cb.save(tmp_path / "bowl")
    with pytest.raises(ValueError, match="rebuild the codebook"):
        Scorer.from_model_folders([tmp_path / "bowl"], device="cpu")
    with pytest.raises(ValueError, match="does not exist"):
        Scorer.from_model_folders([tmp_path / "nothing"], device="cpu")


# ---------------------------------------------------------------------------------------------------------
# With the trained model and the scene renderer

MODEL = REPO / "src" / "rbpose" / "models" / "006_mustard_bottle"
HAVE_MODEL = (MODEL / "codebook.npz").exists() and (MODEL / "encoder.pt").exists()


@pytest.fixture(scope="module")
def trained():
    """The trained mustard-bottle scorer, its codebook and a renderer with the mesh."""
    from rbpose.scene.objects import get_object
    from rbpose.scene.renderer import Renderer, RenderMesh

    scorer = Scorer.from_model_folders([MODEL], device="cpu")
    renderer = Renderer(640, 480, msaa=False)
    yield scorer, RotationCodebook.load(MODEL), RenderMesh.from_object(get_object("006_mustard_bottle")), renderer
    renderer.close()


@pytest.mark.skipif(not HAVE_MODEL, reason="no trained model models/006_mustard_bottle yet")
@pytest.mark.parametrize("background", ["black", "noise"])
@pytest.mark.parametrize("j", [100, 4956, 12000])
def test_trained_model_prefers_the_true_translation(trained, background: str, j: int) -> None:
    """Render the mustard bottle with codebook rotation j (allocentric) at a known translation (its reference
    point ``center_m`` at t); the best similarity at the true translation must beat a wrong depth (z × 1.3,
    z × 0.75) and centres shifted by 0.3 × the crop side, and retrieve rotation j (within 15°)."""
    scorer, cb, mesh, renderer = trained
    t_true = np.array([0.04, -0.03, 0.75])
    R = allocentric_to_egocentric(quaternion_to_matrix(cb.quaternions[j]), t_true)
    Kc = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    out = renderer.render([(mesh, pose_matrix(R, t_true - R @ np.asarray(cb.center_m)))], Kc)
    if background == "black":
        bg = np.zeros_like(out.rgb)
    else:  # smooth grey-ish clutter (no yellow blobs that could pass for the bottle)
        rng = np.random.default_rng(j)
        bg = cv2.GaussianBlur(rng.integers(0, 256, (60, 80, 3), dtype=np.uint8), (0, 0), 1.0)
        bg = (cv2.resize(bg, (640, 480), interpolation=cv2.INTER_CUBIC) * 0.6).astype(np.uint8)
    image = np.where(out.mask[..., None] > 0, out.rgb, bg)
    side = cb.crop_side_px * cb.d_render_m / t_true[2] * 600.0 / cb.f_ref_px
    shift_m = 0.3 * side * t_true[2] / 600.0
    candidates = np.array(
        [t_true, t_true * 1.3, t_true * 0.75, t_true + [shift_m, 0, 0], t_true + [0, -shift_m, 0]], np.float32
    )
    (res,) = scorer.score([ScoreJob("006_mustard_bottle", image, Kc, candidates, np.array([j]), top_k=5)])
    assert res.best[0] > res.best[1:].max() + 0.03, res.best
    assert res.support_sims[0, 0] > 0.9, res.support_sims[:, 0]
    err = quaternion_angle_deg(cb.quaternions[res.top_idx[0, 0]], cb.quaternions[j])
    assert err < 15.0, err


@pytest.mark.skipif(not HAVE_MODEL, reason="no trained model models/006_mustard_bottle yet")
def test_trained_model_batched_and_alone_are_identical(trained) -> None:
    """The shipped encoder (bf16 on AMX CPUs): 3 tracks × 100 particles batched = scored one by one."""
    scorer, cb, mesh, renderer = trained
    t = np.array([0.0, 0.02, 0.8])
    R = allocentric_to_egocentric(quaternion_to_matrix(cb.quaternions[321]), t)
    Kc = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    image = renderer.render([(mesh, pose_matrix(R, t - R @ np.asarray(cb.center_m)))], Kc).rgb
    rng = np.random.default_rng(0)
    jobs = [
        ScoreJob("006_mustard_bottle", image, Kc, (t + rng.normal(0, 0.01, (100, 3))).astype(np.float32),
                 cb.neighbours[321], top_k=10)
        for _ in range(3)
    ]
    for job, res in zip(jobs, scorer.score(jobs), strict=True):
        assert_identical(res, scorer.score([job])[0])
