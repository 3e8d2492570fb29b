"""The Augmented Auto-Encoder network (docs/algorithm.md §3), run-time device choice and the inference encoder.

Two profiles:

- ``full``: 128×128×3 input, 4 × (conv 5×5 stride 2, filters 128/256/256/512, ReLU) → FC → 128-d code (GPU).
- ``fast``: 64×64×3 input, filters 32/64/64/128 → FC → 128-d code (trainable and fast on 2 CPU cores).

The decoder mirrors the encoder: FC → (C4, S/16, S/16) → 4 × transposed conv 5×5 stride 2 with the filters
reversed, a sigmoid on the last layer (RGB in [0, 1]).

Inference goes through :class:`Encoder` (``load_encoder(folder)``): crops (B, S, S, 3) uint8 RGB in, (B, D)
float32 unit rows out, on the device chosen by :func:`select_device` (CUDA if present, else CPU); on a CPU
in the precision measured fastest for the model on this machine (``rbpose.aae.precision``: bf16 where it is
≥ 1.2× faster, as with AMX tiles or AVX-512 BF16; else fp32).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from rbpose.aae.codebook import ModelFolderError

__all__ = [
    "ModelProfile",
    "PROFILES",
    "get_profile",
    "EncoderNet",
    "DecoderNet",
    "AutoEncoder",
    "DeviceChoice",
    "select_device",
    "forced_precision",
    "PRECISIONS",
    "Encoder",
    "load_encoder",
    "load_encoder_net",
    "read_model_json",
    "sha256_file",
    "MODEL_JSON",
    "ENCODER_FILE",
    "DECODER_FILE",
]

MODEL_JSON = "model.json"
ENCODER_FILE = "encoder.pt"
DECODER_FILE = "decoder.pt"
MODEL_FORMAT = 1


@dataclass(frozen=True)
class ModelProfile:
    """Architecture of one auto-encoder profile.

    ``input_size`` side of the square RGB input in pixels (a multiple of 16), ``filters`` the 4 encoder conv
    widths, ``code_dim`` the embedding size, ``kernel`` the conv kernel side.
    """

    name: str
    input_size: int
    filters: tuple[int, int, int, int]
    code_dim: int = 128
    kernel: int = 5

    def __post_init__(self) -> None:
        if self.input_size % 16 != 0 or self.input_size < 16:
            raise ValueError(f"input_size must be a positive multiple of 16, got {self.input_size}")
        if len(self.filters) != 4 or min(self.filters) < 1:
            raise ValueError(f"filters must be 4 positive widths, got {self.filters}")

    def to_json(self) -> dict:
        d = asdict(self)
        d["filters"] = list(self.filters)
        return d


PROFILES: dict[str, ModelProfile] = {
    "full": ModelProfile("full", 128, (128, 256, 256, 512), 128),
    "fast": ModelProfile("fast", 64, (32, 64, 64, 128), 128),
}


def get_profile(name: str) -> ModelProfile:
    """The :class:`ModelProfile` called ``name`` (``fast`` or ``full``)."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown model profile {name!r}; choose one of {sorted(PROFILES)}") from None


class EncoderNet(nn.Module):
    """Images (B, 3, S, S) float in [0, 1] → codes (B, D) (not normalised)."""

    def __init__(self, profile: ModelProfile) -> None:
        super().__init__()
        self.profile = profile
        k = profile.kernel
        layers: list[nn.Module] = []
        c_in = 3
        for c_out in profile.filters:
            layers += [nn.Conv2d(c_in, c_out, k, stride=2, padding=k // 2), nn.ReLU(inplace=True)]
            c_in = c_out
        self.conv = nn.Sequential(*layers)
        side = profile.input_size // 16
        self.fc = nn.Linear(profile.filters[-1] * side * side, profile.code_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv(x)
        return self.fc(torch.flatten(h, 1))


class DecoderNet(nn.Module):
    """Codes (B, D) → reconstructed images (B, 3, S, S) in [0, 1] (sigmoid).

    FC → (C4, S/16, S/16) → 4 × transposed conv 5×5 stride 2 (filters C3, C2, C1, 3). Transposed convs cost
    4× fewer FLOPs than nearest-upsampling + conv at the same widths (they compute at the input resolution),
    which is what makes CPU training affordable.
    """

    def __init__(self, profile: ModelProfile) -> None:
        super().__init__()
        self.profile = profile
        self.side = profile.input_size // 16
        f = profile.filters
        k = profile.kernel
        self.fc = nn.Linear(profile.code_dim, f[-1] * self.side * self.side)
        widths = [f[3], f[2], f[1], f[0]]
        layers: list[nn.Module] = []
        for c_in, c_out in zip(widths, widths[1:] + [3], strict=True):
            layers.append(nn.ConvTranspose2d(c_in, c_out, k, stride=2, padding=k // 2, output_padding=1))
            layers.append(nn.ReLU(inplace=True) if c_out != 3 else nn.Sigmoid())
        self.deconv = nn.Sequential(*layers)
        # Start near the mostly black targets without saturating the sigmoid (σ(−3) ≈ 0.05).
        nn.init.constant_(self.deconv[-2].bias, -3.0)

    def logits(self, z: torch.Tensor) -> torch.Tensor:
        """Pre-sigmoid outputs (B, 3, S, S) (training keeps them in a non-saturated range)."""
        h = torch.relu(self.fc(z)).view(z.shape[0], self.profile.filters[-1], self.side, self.side)
        return self.deconv[:-1](h)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(z))


class AutoEncoder(nn.Module):
    """Encoder + decoder of one profile; ``forward`` returns (reconstruction (B,3,S,S), code (B,D))."""

    def __init__(self, profile: ModelProfile) -> None:
        super().__init__()
        self.profile = profile
        self.encoder = EncoderNet(profile)
        self.decoder = DecoderNet(profile)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.encoder(x)
        return self.decoder(z), z


# ---------------------------------------------------------------------------------------------------------
# Device choice


class DeviceChoice(NamedTuple):
    """Where and in which precision to run: unpacks as ``device, dtype, reason``."""

    device: torch.device
    dtype: torch.dtype
    reason: str


def cpu_has_amx() -> bool:
    """True when this CPU has AMX tiles (bf16 matrix units): the condition for bf16 being fast on CPU."""
    fn = getattr(torch.cpu, "_is_amx_tile_supported", None)
    try:
        return bool(fn()) if fn is not None else False
    except Exception:  # noqa: BLE001 - a private probe may fail on odd builds; then assume no AMX
        return False


def select_device(device: str | torch.device | None = None) -> DeviceChoice:
    """Choose device and dtype for inference / training.

    ``device`` None: CUDA if available (bf16 where supported, else fp16); else CPU with bf16 when the CPU has
    AMX (4–5× faster than fp32 there), else CPU fp32 — a rule of thumb for networks that are not a model
    folder's (training, random weights); :func:`load_encoder` measures the CPU precision instead. An explicit
    ``device``
    ("cpu", "cuda", "cuda:1") forces the device; the dtype follows the same rules. ``$RBPOSE_DEVICE`` and
    ``$RBPOSE_DTYPE`` (:data:`PRECISIONS`) override both.
    """
    env_dev = os.environ.get("RBPOSE_DEVICE")
    if device is None and env_dev:
        device = env_dev
    if device is None:
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        why = "CUDA available" if dev.type == "cuda" else "no CUDA"
    else:
        dev = torch.device(device)
        why = f"device {dev} requested"
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {dev} requested but CUDA is not available")
    if dev.type == "cuda":
        if torch.cuda.is_bf16_supported():
            dtype, why2 = torch.bfloat16, "bf16 (GPU supports it)"
        else:
            dtype, why2 = torch.float16, "fp16"
    elif cpu_has_amx():
        dtype, why2 = torch.bfloat16, "bf16 + channels_last (CPU has AMX tiles)"
    else:
        dtype, why2 = torch.float32, "fp32 (CPU without AMX)"
    forced = forced_precision()
    if forced in TORCH_PRECISIONS:
        dtype, why2 = TORCH_PRECISIONS[forced], f"{forced} ($RBPOSE_DTYPE)"
    return DeviceChoice(dev, dtype, f"{dev.type}: {why}; {why2}")


TORCH_PRECISIONS = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
PRECISIONS = (*TORCH_PRECISIONS, "int8")
"""What ``$RBPOSE_DTYPE`` may name: a torch dtype, or ``int8`` (ONNX Runtime, a model's encoder on a CPU only:
``rbpose.aae.onnx_int8``; elsewhere it leaves the rule's dtype)."""


def forced_precision() -> str | None:
    """The precision ``$RBPOSE_DTYPE`` forces (one of :data:`PRECISIONS`), or None when unset."""
    env_dtype = os.environ.get("RBPOSE_DTYPE")
    if not env_dtype:
        return None
    if env_dtype not in PRECISIONS:
        raise ValueError(f"RBPOSE_DTYPE must be one of {sorted(PRECISIONS)}, got {env_dtype!r}")
    return env_dtype


# ---------------------------------------------------------------------------------------------------------
# Inference encoder


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _crops_to_tensor(crops: np.ndarray | torch.Tensor, size: int) -> torch.Tensor:
    """Validate crops (B, S, S, 3) uint8 and return them as a uint8 torch tensor (B, S, S, 3)."""
    if isinstance(crops, np.ndarray):
        if crops.dtype != np.uint8:
            raise ValueError(f"crops must be uint8 RGB, got dtype {crops.dtype}")
        t = torch.from_numpy(np.ascontiguousarray(crops))
    elif isinstance(crops, torch.Tensor):
        if crops.dtype != torch.uint8:
            raise ValueError(f"crops must be uint8 RGB, got dtype {crops.dtype}")
        t = crops
    else:
        raise ValueError(f"crops must be a numpy array or torch tensor, got {type(crops).__name__}")
    if t.ndim == 3:
        t = t.unsqueeze(0)
    if t.ndim != 4 or t.shape[1] != size or t.shape[2] != size or t.shape[3] != 3:
        raise ValueError(f"crops must have shape (B, {size}, {size}, 3), got {tuple(t.shape)}")
    return t


class Encoder:
    """Inference wrapper: uint8 RGB crops → L2-normalised codes.

    Attributes: ``input_size`` (S, px), ``code_dim`` (D), ``device``, ``dtype`` (compute precision),
    ``sha256`` (checksum of the encoder weights file, "" when built in memory), ``profile``, ``reason``.
    """

    def __init__(self, net: EncoderNet, device: torch.device, dtype: torch.dtype, sha256: str = "",
                 reason: str = "") -> None:
        self.profile = net.profile
        self.input_size = net.profile.input_size
        self.code_dim = net.profile.code_dim
        self.device = torch.device(device)
        self.dtype = dtype
        self.sha256 = sha256
        self.reason = reason
        self.net = net.to(device=self.device, dtype=dtype, memory_format=torch.channels_last).eval()
        for p in self.net.parameters():
            p.requires_grad_(False)

    @property
    def precision(self) -> str:
        """The convolutions' precision by name (``float32``, ``bfloat16``, ...; ``int8`` for ONNX Runtime)."""
        return str(self.dtype).replace("torch.", "")

    def encode(self, crops: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Codes (B, D) float32 with unit rows (on ``self.device``) of crops (B, S, S, 3) uint8 RGB.

        Inputs are scaled to [0, 1] and laid out channels_last in the compute dtype. B may be 0.
        """
        return self.head(self.features(crops))

    def features(self, crops: np.ndarray | torch.Tensor) -> torch.Tensor:
        """The convolutional part: flattened feature maps (B, F) in the compute dtype of crops (B, S, S, 3)
        uint8 RGB (``encode = head ∘ features``)."""
        t = _crops_to_tensor(crops, self.input_size)
        if t.shape[0] == 0:
            side = self.input_size // 16
            return torch.zeros((0, self.profile.filters[-1] * side * side), dtype=self.dtype, device=self.device)
        with torch.inference_mode():
            x = t.to(self.device, non_blocking=True).permute(0, 3, 1, 2).to(self.dtype).div_(255.0)
            x = x.contiguous(memory_format=torch.channels_last)
            return torch.flatten(self.net.conv(x), 1)

    def head(self, features: torch.Tensor) -> torch.Tensor:
        """Unit codes (B, D) float32 of :meth:`features` (the fully connected layer, then L2 normalisation)."""
        if features.shape[0] == 0:
            return torch.zeros((0, self.code_dim), dtype=torch.float32, device=self.device)
        with torch.inference_mode():
            return torch.nn.functional.normalize(self.net.fc(features).float(), dim=1)

    def __repr__(self) -> str:
        return (f"Encoder(profile={self.profile.name}, input_size={self.input_size}, device={self.device}, "
                f"dtype={self.dtype}, sha256={self.sha256[:12]})")


def read_model_json(folder: str | os.PathLike) -> dict:
    """The parsed ``model.json`` of a model folder (clear :class:`ModelFolderError` when missing/corrupt)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ModelFolderError(f"model folder {folder} does not exist")
    path = folder / MODEL_JSON
    if not path.is_file():
        raise ModelFolderError(f"model folder {folder} has no {MODEL_JSON}")
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ModelFolderError(f"{path} is not valid JSON: {e}") from e
    for key in ("profile", "input_size", "code_dim", "filters", "encoder_sha256"):
        if key not in meta:
            raise ModelFolderError(f"{path} lacks the field {key!r}")
    return meta


def profile_from_meta(meta: dict) -> ModelProfile:
    """The :class:`ModelProfile` recorded in a ``model.json`` dict."""
    try:
        return ModelProfile(str(meta["profile"]), int(meta["input_size"]), tuple(int(f) for f in meta["filters"]),
                            int(meta["code_dim"]), int(meta.get("kernel", 5)))
    except (KeyError, TypeError, ValueError) as e:
        raise ModelFolderError(f"model.json has an invalid architecture description: {e}") from e


def load_state_dict_file(path: Path) -> dict[str, torch.Tensor]:
    """A state dict saved with ``torch.save`` (weights only), with a clear error for missing/corrupt files."""
    if not path.is_file():
        raise ModelFolderError(f"model folder {path.parent} has no {path.name}")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises several types for truncated / foreign files
        raise ModelFolderError(f"{path} could not be read as a torch state dict ({type(e).__name__}: {e})") from e
    if not isinstance(sd, dict):
        raise ModelFolderError(f"{path} does not hold a state dict")
    return sd


def load_encoder_net(folder: str | os.PathLike) -> tuple[EncoderNet, str]:
    """The fp32 :class:`EncoderNet` of a model folder and the sha256 of its ``encoder.pt``, checked against
    ``model.json``'s ``encoder_sha256`` (a mismatch, a missing or foreign file raise :class:`ModelFolderError`)."""
    folder = Path(folder)
    meta = read_model_json(folder)
    profile = profile_from_meta(meta)
    path = folder / ENCODER_FILE
    if not path.is_file():
        raise ModelFolderError(f"model folder {folder} has no {ENCODER_FILE}")
    digest = sha256_file(path)
    if digest != meta["encoder_sha256"]:
        raise ModelFolderError(
            f"{path} has sha256 {digest[:16]}… but {MODEL_JSON} records {str(meta['encoder_sha256'])[:16]}…: "
            "the weights file was replaced or corrupted")
    sd = load_state_dict_file(path)
    net = EncoderNet(profile)
    try:
        net.load_state_dict({k: v.float() for k, v in sd.items()})
    except RuntimeError as e:
        raise ModelFolderError(f"{path} does not match the architecture in {MODEL_JSON}: {e}") from e
    return net, digest


def load_encoder(folder: str | os.PathLike, device: str | torch.device | None = None) -> Encoder:
    """The inference :class:`Encoder` of a model folder (``model.json`` + ``encoder.pt``).

    Checks the weights file against ``model.json``'s ``encoder_sha256`` (a mismatch raises
    :class:`ModelFolderError`). ``device`` None: :func:`select_device`'s choice; on a CPU the precision is the
    one measured fastest for these weights on this machine (``rbpose.aae.precision``) unless ``$RBPOSE_DTYPE``
    forces one.
    """
    net, digest = load_encoder_net(folder)
    profile = net.profile
    choice = select_device(device)
    if choice.device.type == "cpu" and forced_precision() in (None, "int8"):
        from rbpose.aae.onnx_int8 import calibration_crops
        from rbpose.aae.precision import cpu_encoder

        # measured once per machine and model, then cached; int8 is calibrated on renders of the object
        return cpu_encoder(net, digest, lambda: calibration_crops(folder, profile.input_size),
                           only=forced_precision())
    return Encoder(net, choice.device, choice.dtype, sha256=digest, reason=choice.reason)
