"""One source of defaults: every constructor that a config section feeds defaults to that
section's values, so a hand-built object behaves like the one ``from_config`` builds for the
shipped config (the Localiser's own check is in test_localiser.py)."""

import dataclasses
import inspect

import pytest

from hotfloc_core import config as C
from hotfloc_core.candidate_cache import CandidateCache
from hotfloc_core.database import MapDatabase
from hotfloc_core.localiser import RefineSettings
from hotfloc_core.model.backbone import HOTFormerBackbone
from hotfloc_core.model.local_context import LocalContext
from hotfloc_core.model.msgv import MSGV
from hotfloc_core.model.polar import PolarDescriptor
from hotfloc_core.model.pooling import PyramidAttnPool
from hotfloc_core.model.registration import RegistrationHead
from hotfloc_core.preprocess import Preprocessor
from hotfloc_core.rerank.sgv import SGVReranker
from hotfloc_core.train.augmentation import Augmenter

# (constructor, config section, {keyword: config field} where the names differ,
#  keywords whose default is deliberately not the config's, with the reason)
CONSTRUCTORS = [
    (RegistrationHead, C.RegistrationConfig, {}, {}),
    (RefineSettings, C.RefineConfig, {}, {}),
    # The fusion layer exists only in networks with the polar branch: from_config(cfg, dims)
    # without ``polar=True`` builds no fusion either, which is what the default gives.
    (MSGV, C.MSGVConfig, {}, {'polar_fusion'}),
    (PolarDescriptor, C.PolarConfig, {}, set()),
    (HOTFormerBackbone, C.BackboneConfig, {}, set()),
    (PyramidAttnPool, C.PoolingConfig, {}, set()),
    (Preprocessor, C.PreprocessConfig, {}, set()),
    (SGVReranker, C.SGVConfig, {}, set()),
    (LocalContext, C.LocalContextConfig, {}, set()),
    (Augmenter, C.TrainAugmentConfig, {}, set()),
    (MapDatabase.open, C.RetrievalConfig, {'nprobe': 'ivf_nprobe'}, set()),
    (CandidateCache, C.RuntimeConfig, {'size': 'candidate_cache'}, set()),
]


def _plain(value):
    return list(value) if isinstance(value, (list, tuple)) else value


def _ids(entry):
    return entry[0].__qualname__


@pytest.mark.parametrize('entry', CONSTRUCTORS, ids=_ids)
def test_keyword_defaults_are_the_config_defaults(entry):
    fn, section, aliases, exempt = entry
    cfg = section()
    fields = {f.name for f in dataclasses.fields(section)}
    checked, wrong = 0, []
    for name, p in inspect.signature(fn).parameters.items():
        key = aliases.get(name, name)
        if key not in fields or name in exempt or p.default is inspect.Parameter.empty:
            continue
        checked += 1
        if p.default is None:       # None = "the config's value" (e.g. RegistrationHead.blocks)
            continue
        if _plain(p.default) != _plain(getattr(cfg, key)):
            wrong.append(f'{name}={p.default!r} (config {getattr(cfg, key)!r})')
    assert not wrong, f'{fn.__qualname__} defaults differ from {section.__name__}: {wrong}'
    assert checked or fn in (HOTFormerBackbone, PyramidAttnPool), 'nothing compared'


def test_registration_head_defaults_build_the_configured_head():
    cfg = C.HotflocConfig().model.registration
    dims = [32, 32, 32]
    hand, configured = RegistrationHead(dims), RegistrationHead.from_config(cfg, dims)
    for key in ('num_correspondences', 'acceptance_radius_m', 'hypotheses', 'spectral_top',
                'patch_mode', 'patch_size', 'confidence_threshold', 'mutual_topk',
                'correspondence_threshold', 'refinement_steps', 'fine_level',
                'matching_radius_m', 'positive_overlap', 'num_gt_patches'):
        assert getattr(hand, key) == getattr(configured, key), key
    assert hand.optimal_transport.iterations == configured.optimal_transport.iterations
    assert hand.transformer.blocks == configured.transformer.blocks


def test_refine_settings_default_is_the_configured_refinement():
    assert RefineSettings() == RefineSettings.from_config(C.HotflocConfig().refine)
    assert RefineSettings().candidates > 0      # the shipped config refines


def test_every_config_fed_constructor_is_checked():
    """A new ``from_config`` on a class of these modules needs an entry in CONSTRUCTORS."""
    checked = {fn.__qualname__.split('.')[0] for fn, *_ in CONSTRUCTORS}
    for cls in (RegistrationHead, RefineSettings, MSGV, PolarDescriptor, HOTFormerBackbone,
                PyramidAttnPool, Preprocessor, SGVReranker, LocalContext, Augmenter,
                MapDatabase):
        assert hasattr(cls, 'from_config') and cls.__name__ in checked
