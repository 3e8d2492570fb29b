"""Training an Augmented Auto-Encoder for one object, then building its codebook (``rbpose train``).

Steps (docs/algorithm.md §3):

1. Pick the view geometry from the mesh (:func:`rbpose.aae.views.choose_geometry`) and render (or reuse) the
   cache of clean views at uniformly random viewing directions, ``<out>/cache/views.npz``.
2. Each iteration draws a batch of cached views, gives each a uniformly random in-plane rotation and a RoI
   scale / shift jitter (input and target alike), and augments the input only (backgrounds, occluders,
   dropout, lighting, colour, blur, noise): :func:`rbpose.aae.augment.augment_batch`.
3. Bootstrapped L2 loss (worst 1/4 of the pixels), Adam (lr 2e-4), batch 64; bf16 autocast on AMX CPUs and
   on CUDA. A small penalty keeps the decoder's pre-sigmoid outputs within ±6 (a saturated sigmoid gives no
   gradient: the all-black collapse).
4. Checkpoints (``<out>/checkpoint.pt``: model, optimiser, iteration, RNG states, loss history) every
   ``checkpoint_every`` iterations, on Ctrl-C and at a time limit; ``resume=True`` continues from one. A
   preview (``<out>/preview.png``: input / target / output rows) is written with each checkpoint.
5. At the end: ``encoder.pt`` / ``decoder.pt`` (fp16) + ``model.json``, then the codebook.

The same seed, thread count and machine give the same weights.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from rbpose.aae.augment import AugmentConfig, BackgroundPool, augment_batch
from rbpose.aae.loss import bootstrapped_l2
from rbpose.aae.model import AutoEncoder, get_profile, select_device
from rbpose.aae.model_folder import git_revision, save_model_folder
from rbpose.aae.target_object import TargetObject, resolve_object
from rbpose.aae.views import ViewRenderer, choose_geometry, load_or_render_relit_views, load_or_render_training_views
from rbpose.scene.renderer import COLOUR_REVISION

__all__ = ["TrainConfig", "TrainResult", "CheckpointExistsError", "train", "background_pool", "CHECKPOINT_FILE",
           "PREVIEW_FILE"]

CHECKPOINT_FILE = "checkpoint.pt"
PREVIEW_FILE = "preview.png"


class CheckpointExistsError(ValueError):
    """The output folder already holds a training checkpoint and ``resume`` was not asked for."""


@dataclass
class TrainConfig:
    """What to train. ``iters`` total iterations (a resumed run continues up to it)."""

    object_name: str | None = None
    mesh_path: str | None = None
    mesh_name: str | None = None  # the object's name for a mesh file (default: the file's stem)
    units: str = "m"
    profile: str = "fast"
    iters: int = 3000
    batch_size: int = 64
    lr: float = 2e-4
    seed: int = 0
    n_views: int = 4000
    # Randomly lit renders of each view (views.random_view_lights), shown as the input of a p_relit share of
    # the samples; the target keeps the codebook's light. 0: off (the models up to session 15).
    relit_per_view: int = 0
    p_relit: float = 0.75
    bootstrap_fraction: float = 0.25
    # Penalty on decoder logits beyond ±logit_bound: a decoder whose sigmoid saturates (logits → −100s, all
    # black output) gets no L2 gradient and never recovers; measured on 035_power_drill without it.
    logit_penalty: float = 0.01
    logit_bound: float = 6.0
    f_ref_px: float = 500.0
    checkpoint_every: int = 250
    spacing_deg: float = 10.0
    # 1 thread: on a shared 2-core machine two OpenMP threads stall on each other (measured 3 s/it vs 0.13)
    threads: int = 1
    save_decoder: bool = True
    build_codebook: bool = True
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def to_json(self) -> dict:
        d = asdict(self)
        d["augment"] = self.augment.to_json()
        return d


@dataclass
class TrainResult:
    """Outcome: ``status`` "done" | "interrupted" | "time_limit"; ``iteration`` reached; ``losses``."""

    status: str
    iteration: int
    out_dir: Path
    losses: list[float]
    train_seconds: float


def _preview_png(path: Path, x: torch.Tensor, y: torch.Tensor, out: torch.Tensor, n: int = 8) -> None:
    """Rows input / target / output of the first ``n`` samples, as a PNG."""
    import cv2

    rows = []
    for t in (x, y, out):
        imgs = (t[:n].float().clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
        rows.append(np.concatenate(list(imgs), axis=1))
    grid = np.concatenate(rows, axis=0)
    tmp = path.with_name(path.stem + ".part.png")
    cv2.imwrite(str(tmp), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    os.replace(tmp, path)


def background_pool(size: int, seed: int) -> BackgroundPool:
    """Training backgrounds: patches of the photos in ``assets/backgrounds/`` and of the surface textures in
    ``assets/textures/`` (wood, stone, metal, fabric), plus procedural noise textures (a quarter of the pool), so
    that no one photo collection's look is learnt as "background"; noise textures alone when no image is there."""
    from rbpose.scene.assets import background_images, texture_images

    paths = background_images() + texture_images()
    if not paths:
        return BackgroundPool.noise(size, seed=seed)
    photos = BackgroundPool.from_images(paths, size, seed=seed)
    noise = BackgroundPool.noise(size, n=max(4, photos.patches.shape[0] // 3), seed=seed + 1)
    return BackgroundPool(torch.cat([photos.patches, noise.patches]),
                          f"{len(background_images())} photos + {len(texture_images())} textures + noise")


def _checkpoint_compatible(ck: dict, cfg: TrainConfig) -> None:
    old = ck.get("config", {})
    for key in ("object_name", "mesh_path", "profile", "seed", "n_views", "batch_size"):
        if old.get(key) != getattr(cfg, key):
            raise ValueError(f"checkpoint was trained with {key}={old.get(key)!r}, this run asks for "
                             f"{getattr(cfg, key)!r}; use another --out or the same settings")
    if int(old.get("relit_per_view", 0)) != cfg.relit_per_view:
        raise ValueError(f"checkpoint was trained with relit_per_view={old.get('relit_per_view', 0)!r}, this run "
                         f"asks for {cfg.relit_per_view!r}; use another --out or the same settings")


class _Session:
    """One training run's state: the model, optimiser and random generators, the fixed preview batch, and the
    loss history; checkpoints and the final model folder are written from here."""

    def __init__(self, cfg: TrainConfig, out: Path, views: torch.Tensor, pool: BackgroundPool, profile,
                 relit: torch.Tensor | None = None) -> None:
        choice = select_device()
        self.cfg, self.out, self.views, self.pool, self.profile, self.choice = cfg, out, views, pool, profile, choice
        self.relit = relit  # (N, K, 3, S, S) uint8 or None
        self.device = choice.device
        self.use_bf16 = choice.dtype == torch.bfloat16
        self.amp_dtype = choice.dtype if choice.dtype != torch.float32 else torch.bfloat16
        torch.manual_seed(cfg.seed)
        self.model = AutoEncoder(profile).to(self.device).to(memory_format=torch.channels_last)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.losses: list[float] = []
        self.iteration, self.train_seconds = 0, 0.0
        self.t_loop = time.monotonic()

    @property
    def checkpoint_path(self) -> Path:
        return self.out / CHECKPOINT_FILE

    def restore(self) -> None:
        """Continue from the checkpoint, if there is one (model, optimiser, generators, losses)."""
        if not self.checkpoint_path.exists():
            return
        ck = torch.load(self.checkpoint_path, map_location="cpu", weights_only=False)
        _checkpoint_compatible(ck, self.cfg)
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.gen.set_state(ck["generator"])
        torch.set_rng_state(ck["torch_rng"])
        self.iteration, self.losses = int(ck["iteration"]), list(ck["losses"])
        self.train_seconds = float(ck["train_seconds"])

    def fix_preview_batch(self) -> None:
        """A fixed preview batch (own generator) so that previews of successive checkpoints are comparable."""
        pg = torch.Generator().manual_seed(self.cfg.seed + 7)
        pidx = torch.randint(0, self.views.shape[0], (8,), generator=pg)
        self.px, self.py = augment_batch(self.views[pidx], self.pool, self.cfg.augment, pg,
                                         input_rgb=self._input_rgb(pidx, pg))

    def _input_rgb(self, idx: torch.Tensor, g: torch.Generator) -> torch.Tensor | None:
        """The input colours of views ``idx``: a random relit render on a ``p_relit`` share, else the view's."""
        if self.relit is None:
            return None
        b, k = idx.shape[0], self.relit.shape[1]
        pick = torch.randint(0, k, (b,), generator=g)
        use = torch.rand(b, generator=g) < self.cfg.p_relit
        lit = self.relit[idx, pick]
        return torch.where(use.view(b, 1, 1, 1), lit, self.views[idx, :3])

    def step(self) -> float:
        """One optimisation step on a fresh augmented batch; returns its loss."""
        cfg = self.cfg
        idx = torch.randint(0, self.views.shape[0], (cfg.batch_size,), generator=self.gen)
        x, y = augment_batch(self.views[idx], self.pool, cfg.augment, self.gen,
                             input_rgb=self._input_rgb(idx, self.gen))
        x = x.to(self.device).contiguous(memory_format=torch.channels_last)
        y = y.to(self.device)
        with torch.autocast(self.device.type, dtype=self.amp_dtype, enabled=self.use_bf16):
            logits = self.model.decoder.logits(self.model.encoder(x))
        logits = logits.float()
        loss = bootstrapped_l2(torch.sigmoid(logits), y, cfg.bootstrap_fraction)
        if cfg.logit_penalty > 0:
            loss = loss + cfg.logit_penalty * torch.relu(logits.abs() - cfg.logit_bound).pow(2).mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"loss became {loss.item()} at iteration {self.iteration}")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.iteration += 1
        self.losses.append(float(loss.item()))
        return self.losses[-1]

    def save_checkpoint(self) -> None:
        state = {
            "model": self.model.state_dict(), "optimizer": self.opt.state_dict(), "generator": self.gen.get_state(),
            "torch_rng": torch.get_rng_state(), "iteration": self.iteration, "losses": self.losses,
            "train_seconds": self.train_seconds + (time.monotonic() - self.t_loop), "config": self.cfg.to_json(),
        }
        tmp = self.checkpoint_path.with_name(self.checkpoint_path.name + ".part")
        torch.save(state, tmp)
        os.replace(tmp, self.checkpoint_path)
        self.model.eval()
        with torch.no_grad(), torch.autocast(self.device.type, dtype=self.amp_dtype, enabled=self.use_bf16):
            pout, _ = self.model(self.px.to(self.device).contiguous(memory_format=torch.channels_last))
        self.model.train()
        _preview_png(self.out / PREVIEW_FILE, self.px, self.py, pout.float().cpu())

    def loop(self, start_s: float, time_limit_s: float | None, progress: bool, name: str) -> str:
        """Iterate to ``cfg.iters``: "done", "time_limit" or "interrupted" (Ctrl-C); checkpoints on the way."""
        from tqdm import tqdm

        cfg = self.cfg
        self.t_loop = time.monotonic()
        status = "done"
        bar = tqdm(total=cfg.iters, initial=self.iteration, desc=f"train {name}", unit="it", disable=not progress)
        self.model.train()
        try:
            while self.iteration < cfg.iters:
                self.step()
                it = self.iteration
                bar.update(1)
                if it % 10 == 0:
                    bar.set_postfix(loss=f"{np.mean(self.losses[-50:]):.4f}")
                if it % cfg.checkpoint_every == 0 and it < cfg.iters:
                    self.save_checkpoint()
                if time_limit_s is not None and time.monotonic() - start_s > time_limit_s and it < cfg.iters:
                    status = "time_limit"
                    break
        except KeyboardInterrupt:
            status = "interrupted"
        finally:
            bar.close()
        self.save_checkpoint()
        self.train_seconds += time.monotonic() - self.t_loop
        return status

    def write_model_folder(self, target: TargetObject, geometry) -> None:
        """The finished model: encoder (and decoder), metadata, loss log."""
        losses, cfg = self.losses, self.cfg
        meta = {
            "object": target.to_json(),
            "geometry": geometry.to_json(),
            "training": cfg.to_json(),
            "train_stats": {
                "iterations": self.iteration,
                "train_seconds": round(self.train_seconds, 1),
                "final_loss_mean50": float(np.mean(losses[-50:])) if losses else None,
                "first_loss_mean50": float(np.mean(losses[:50])) if losses else None,
                "device": self.choice.reason,
                "threads": cfg.threads,
                "background_pool": self.pool.source,
                "render_colour_revision": COLOUR_REVISION,
            },
            "git_revision": git_revision(),
        }
        model_cpu = AutoEncoder(self.profile)
        model_cpu.load_state_dict({k: v.cpu() for k, v in self.model.state_dict().items()})
        save_model_folder(self.out, model_cpu, meta, save_decoder=cfg.save_decoder)
        (self.out / "train_log.json").write_text(json.dumps(
            {"losses_every_10": [round(float(np.mean(losses[i:i + 10])), 5) for i in range(0, len(losses), 10)],
             "train_seconds": round(self.train_seconds, 1)}))


def train(cfg: TrainConfig, out_dir: str | os.PathLike, resume: bool = False, progress: bool = True,
          time_limit_s: float | None = None, target: TargetObject | None = None) -> TrainResult:
    """Train (or resume) and, when the last iteration is reached, write the model folder and its codebook.

    ``time_limit_s``: stop cleanly (checkpoint saved, status "time_limit") after that many seconds.
    Ctrl-C saves a checkpoint and returns status "interrupted".
    """
    t_start = time.monotonic()
    out = Path(out_dir)
    ck_path = out / CHECKPOINT_FILE
    if ck_path.exists() and not resume:
        raise CheckpointExistsError(f"{ck_path} exists: pass --resume to continue it, or choose another --out")
    torch.set_num_threads(max(1, cfg.threads))
    profile = get_profile(cfg.profile)
    target = resolve_object(cfg.object_name, cfg.mesh_path, cfg.units, cfg.mesh_name) if target is None else target
    out.mkdir(parents=True, exist_ok=True)
    geometry = choose_geometry(target.vertices, target.diameter_m, profile.input_size, cfg.f_ref_px)
    view_renderer = ViewRenderer(target.render_mesh, geometry)
    try:
        cache = load_or_render_training_views(out, view_renderer, cfg.n_views, cfg.seed, progress=progress)
        views = torch.from_numpy(cache.views).permute(0, 3, 1, 2).contiguous()  # (N, 4, S, S) uint8
        relit = None
        if cfg.relit_per_view > 0:
            lit = load_or_render_relit_views(out, view_renderer, cache, cfg.relit_per_view, cfg.seed, progress)
            relit = torch.from_numpy(lit).permute(0, 1, 4, 2, 3).contiguous()  # (N, K, 3, S, S) uint8
        session = _Session(cfg, out, views, background_pool(profile.input_size, cfg.seed), profile, relit)
        session.restore()
        session.fix_preview_batch()
        status = session.loop(t_start, time_limit_s, progress, target.name)
        result = TrainResult(status, session.iteration, out, session.losses, session.train_seconds)
        if status != "done":
            return result
        session.write_model_folder(target, geometry)
        if cfg.build_codebook:
            from rbpose.aae.codebook_build import build_codebook

            build_codebook(out, spacing_deg=cfg.spacing_deg, progress=progress, target=target,
                           renderer=view_renderer.renderer)
        return result
    finally:
        view_renderer.close()
