"""HOTFLoc: backbone + global descriptor (+ MSGV and registration heads); weights I/O.

``HOTFLoc.encode(clouds)`` turns a list of preprocessed clouds ((N_i, 3) float32 metres, body
frame) into an ``Encoding``: S LevelFeatures fine -> coarse (octant centroids in metres, features,
parent links, batch ids) and a (B, 256) unit-norm global descriptor. The descriptor comes from the
yaw-invariant polar BEV branch (``model.polar.enabled``, the shipped cpu-small model) or from the
paper's pyramid attention pooling of the octree features.

Weights are safetensors files; the metadata holds the model config JSON (``model_config``), the
fingerprint (``fingerprint``) and whatever the caller adds. Never pickle.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hotfloc_core.config import REGISTRATION_INFERENCE_KEYS, ModelConfig, model_config_from_dict
from hotfloc_core.errors import ConfigError, HotflocError, ModelError
from hotfloc_core.model.backbone import HOTFormerBackbone
from hotfloc_core.model.layers import eval_mode
from hotfloc_core.model.local_context import LocalContext
from hotfloc_core.model.polar import PolarDescriptor
from hotfloc_core.model.pooling import PyramidAttnPool
from hotfloc_core.types import Encoding, LevelFeatures

log = logging.getLogger(__name__)

DEFAULT_WEIGHTS_NAME = 'cpu-small.safetensors'
PACKAGE = 'hotfloc_ros'
# Tensors of the local context head: outside the fingerprint (see HOTFLoc.fingerprint).
LOCAL_CONTEXT_PREFIX = 'local_context.'


class HOTFLoc(nn.Module):
    """The whole network. Attributes: backbone, pooling or polar (whichever makes the global
    descriptor; the other is None), msgv, registration, level_dims."""

    def __init__(self, backbone: HOTFormerBackbone, pooling: PyramidAttnPool | None,
                 msgv: nn.Module | None = None, registration: nn.Module | None = None,
                 model_cfg: ModelConfig | None = None,
                 polar: PolarDescriptor | None = None,
                 local_context: LocalContext | None = None) -> None:
        super().__init__()
        if (pooling is None) == (polar is None):
            raise ConfigError('model: exactly one of pooling and polar makes the descriptor')
        self.backbone = backbone
        self.pooling = pooling
        self.polar = polar
        self.local_context = local_context     # SpectralGV's keypoint features, or None
        self.msgv = msgv
        self.registration = registration
        self.model_cfg = model_cfg if model_cfg is not None else ModelConfig()
        self.level_dims: list[int] = list(backbone.channels)

    @classmethod
    def from_config(cls, model_cfg: ModelConfig, heads: bool = True) -> HOTFLoc:
        """Build from a ``ModelConfig``; ``heads=False`` skips the MSGV / registration heads."""
        backbone = HOTFormerBackbone.from_config(model_cfg.backbone)
        level_dims = list(backbone.channels)
        pooling = polar = None
        if model_cfg.polar.enabled:
            polar = PolarDescriptor.from_config(model_cfg.polar)
        else:
            pooling = PyramidAttnPool.from_config(model_cfg.pooling, level_dims)
        msgv = registration = local_context = None
        if heads and model_cfg.local_context.enabled:
            local_context = LocalContext.from_config(model_cfg.local_context)
        if heads:
            from hotfloc_core.model.msgv import MSGV
            from hotfloc_core.model.registration import RegistrationHead

            msgv = MSGV.from_config(model_cfg.msgv, level_dims, polar=polar is not None)
            registration = RegistrationHead.from_config(model_cfg.registration, level_dims)
        return cls(backbone, pooling, msgv, registration, model_cfg, polar, local_context)

    @property
    def polar_weighted(self) -> bool:
        """Whether the polar alignment maps carry coverage weights (compare them with
        ``aligned_similarity(..., weighted=True)``, ``PolarMaps.weighted``)."""
        return self.polar is not None and self.polar.coverage_weighted

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def forward(self, clouds: list[Tensor], backbone_autocast: torch.dtype | None = None
                ) -> Encoding:
        """Encode with autograd (training); clouds: list of (N_i, 3) float32 metres.
        ``backbone_autocast``: run the octree backbone alone under that autocast dtype (its
        level features are cast back to float32; the descriptor branch stays float32)."""
        device = self.device
        clouds = [torch.as_tensor(c, dtype=torch.float32).to(device) for c in clouds]
        if backbone_autocast is None:
            out = self.backbone(clouds)
        else:
            with torch.autocast(device.type, dtype=backbone_autocast):
                out = self.backbone(clouds)
            out = dataclasses.replace(out, feats=[f.float() for f in out.feats])
        polar_maps = None
        if self.polar is not None:
            polar_maps, global_desc = self.polar.maps_and_descriptors(self.polar.bev(clouds))
        else:
            batches = [lv.batch for lv in out.levels]
            global_desc = self.pooling(out.feats, batches, out.octree.batch_size)
        levels = []
        for s, (lv, f) in enumerate(zip(out.levels, out.feats)):
            parent = lv.parent if s + 1 < len(out.levels) else torch.full_like(lv.parent, -1)
            levels.append(LevelFeatures(lv.centroid_m, f, parent, lv.batch))
        return Encoding(levels, global_desc, polar_maps)

    def encode(self, clouds: list[Tensor | np.ndarray],
               autocast: torch.dtype | None = None) -> Encoding:
        """Batched inference (eval mode, no autograd) -> Encoding (B = len(clouds)).

        ``autocast``: run the octree backbone under ``torch.autocast`` with that dtype (bf16 on
        a CPU with native bf16, ``hotfloc_core.precision``); the polar descriptor branch stays
        float32, so retrieval and re-ranking are float32's to the bit, and the local features
        come back float32. A pooling model (no polar branch) pools under autocast too (its
        descriptor re-normalised after the cast)."""
        with eval_mode(self), torch.inference_mode():
            if autocast is None:
                return self.forward(clouds)
            if self.polar is not None:
                return self.forward(clouds, backbone_autocast=autocast)
            with torch.autocast(self.device.type, dtype=autocast):
                enc = self.forward(clouds)
            levels = [dataclasses.replace(lv, feats=lv.feats.float()) for lv in enc.levels]
            return Encoding(levels, F.normalize(enc.global_desc.float(), dim=1), None)

    def config_json(self) -> str:
        return json.dumps(dataclasses.asdict(self.model_cfg), sort_keys=True)

    def fingerprint(self) -> str:
        """sha256 over the model config JSON and every tensor of the state dict (name + bytes).

        Left out because no map entry depends on them, so changing them keeps maps valid: the
        registration head's inference settings (``REGISTRATION_INFERENCE_KEYS``) and the local
        context head (``local_context.*`` and ``model.local_context``: SpectralGV computes a
        candidate's features from the centroids the entry stores, at re-ranking time)."""
        cfg = dataclasses.asdict(self.model_cfg)
        for key in REGISTRATION_INFERENCE_KEYS:
            cfg['registration'].pop(key, None)
        if not cfg['polar']['enabled']:     # no tensor depends on them: pooling models keep
            cfg.pop('polar')                # the fingerprint they had before the branch
            cfg['msgv'].pop('polar_fusion', None)
        elif not cfg['polar'].get('coverage_power'):    # files from before the coverage weights
            cfg['polar'].pop('coverage_power', None)    # keep their fingerprints
            cfg['polar'].pop('coverage_scale', None)
        cfg.pop('local_context')
        h = hashlib.sha256(json.dumps(cfg, sort_keys=True).encode())
        for name, t in sorted(self.state_dict().items()):
            if name.startswith(LOCAL_CONTEXT_PREFIX):
                continue
            h.update(name.encode())
            h.update(str(tuple(t.shape)).encode())
            h.update(t.detach().to('cpu', torch.float32).contiguous().numpy().tobytes())
        return h.hexdigest()


def save_network(net: HOTFLoc, path: str | Path, metadata: dict | None = None) -> None:
    """Write weights + model config + fingerprint to a safetensors file (atomic rename)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in
            (metadata or {}).items()}
    meta['model_config'] = net.config_json()
    meta['fingerprint'] = net.fingerprint()
    tensors = {k: v.detach().to('cpu').contiguous() for k, v in net.state_dict().items()}
    tmp = path.with_name(path.name + '.tmp')
    save_file(tensors, str(tmp), metadata=meta)
    tmp.replace(path)


def save_derived(net: HOTFLoc, source: str | Path, path: str | Path, key: str,
                 info: dict) -> None:
    """Save ``net`` as a weights file derived from ``source``: the source's metadata (minus
    model_config / fingerprint, recomputed) plus ``info`` as JSON under ``key``."""
    meta = {k: v for k, v in read_metadata(source).items()
            if k not in ('model_config', 'fingerprint')}
    meta[key] = json.dumps(info)
    save_network(net, path, meta)


def read_metadata(path: str | Path) -> dict[str, str]:
    """The metadata dict of a safetensors weights file (ModelError if unreadable)."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework='pt') as f:
            return dict(f.metadata() or {})
    except FileNotFoundError as exc:
        raise ModelError(f'weights file not found: {path}') from exc
    except Exception as exc:  # safetensors raises SafetensorError / OSError on corrupt files
        raise ModelError(f'{path}: not a readable safetensors weights file ({exc})') from exc


def load_network(path: str | Path | None = None, device: str | torch.device = 'cpu',
                 heads: bool = True) -> HOTFLoc:
    """Load a network saved by ``save_network``; ``path=None`` = ``default_weights_path()``."""
    from safetensors.torch import load_file

    if path is None:
        path = default_weights_path()
        if not path.is_file():
            raise ModelError(f'no trained weights found at {path} (train with `hotfloc train` '
                             'or pass a weights path)')
    path = Path(path)
    if not path.is_file():
        raise ModelError(f'weights file not found: {path}')
    meta = read_metadata(path)
    if 'model_config' not in meta:
        raise ModelError(f'{path}: no model_config in the metadata (not a hotfloc weights file)')
    try:
        stored = json.loads(meta['model_config'])
        # Weights saved before the polar branch existed make their descriptor by pooling.
        stored.setdefault('polar', {'enabled': False})
        stored['polar'].setdefault('coverage_power', 0.0)        # saved before coverage weights
        stored.setdefault('local_context', {'enabled': False})     # saved before the head
        cfg = model_config_from_dict(stored)
    except (json.JSONDecodeError, ConfigError) as exc:
        raise ModelError(f'{path}: invalid model_config in the metadata: {exc}') from exc
    try:
        state = load_file(str(path), device='cpu')
    except Exception as exc:
        raise ModelError(f'{path}: cannot read the tensors ({exc})') from exc
    try:
        net = HOTFLoc.from_config(cfg, heads=heads)
    except HotflocError as exc:
        raise ModelError(f'{path}: cannot build the stored model config: {exc}') from exc
    if not heads:
        keep = ('backbone.', 'pooling.', 'polar.')
        state = {k: v for k, v in state.items() if k.startswith(keep)}
    missing, unexpected = _compare_keys(net, state)
    if missing or unexpected:
        raise ModelError(f'{path}: weights do not match the model config '
                         f'(missing {missing[:5]}, unexpected {unexpected[:5]})')
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ModelError(f'{path}: weights do not match the model config: {exc}') from exc
    if heads and meta.get('fingerprint') and meta['fingerprint'] != net.fingerprint():
        raise ModelError(f'{path}: fingerprint mismatch (file corrupted or edited)')
    net.eval()
    log.info('loaded %s (%s)', path, meta.get('fingerprint', '')[:12])
    return net.to(device)


def _compare_keys(net: nn.Module, state: dict) -> tuple[list[str], list[str]]:
    own = set(net.state_dict())
    return sorted(own - set(state)), sorted(set(state) - own)


SOURCE_WEIGHTS_DIR = Path(__file__).resolve().parents[2] / 'weights'


def default_weights_path() -> Path:
    """``weights/cpu-small.safetensors`` in the source tree, else in the installed share dir
    (``ament_index_python``, imported lazily); the source-tree path when neither exists."""
    source = SOURCE_WEIGHTS_DIR / DEFAULT_WEIGHTS_NAME
    if source.is_file():
        return source
    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory(PACKAGE)) / 'weights' / DEFAULT_WEIGHTS_NAME
        if share.is_file():
            return share
    except Exception:  # not installed with ament, or ament_index_python missing
        pass
    return source
