"""The feature cache knows what it holds: a cache built with other settings is refused, with the
differences named, through NAVSIM's caching path (the stand-in loop here, NAVSIM's own cache files
where the devkit is installed), instead of a late shape failure or a silent reuse."""

from __future__ import annotations

import gzip
import pickle

import pytest
import torch
from _openscene_fixture import write_openscene_tree
from _tiny_config import tiny_test_config

from navsim_wajepa.agent import cache_fingerprint
from navsim_wajepa.agent.agent import WAJEPAAgent
from navsim_wajepa.agent.cache_fingerprint import (
    CacheFingerprintError,
    FingerprintCheck,
    decode_fingerprint,
    target_settings,
)
from navsim_wajepa.data.camera_list import CAMERAS_KEY
from navsim_wajepa.devkit import SceneFilter, TrajectorySampling
from navsim_wajepa.devkit.scene_loading import OpenSceneLogs
from navsim_wajepa.devkit.training import SceneFeatureDataset, scene_entries, train_agent

SAMPLING = TrajectorySampling(time_horizon=4, interval_length=0.5)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> OpenSceneLogs:
    root = tmp_path_factory.mktemp("openscene")
    write_openscene_tree(root, num_frames={"log_a": 13})
    return OpenSceneLogs.from_data_root(root, "mini", scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8,
                                                                               frame_interval=1))


def _cached_dataset(logs, agent, cache_path):
    """NAVSIM's Dataset with a cache and force_cache_computation=false: tokens already cached are read as they are."""
    return SceneFeatureDataset(scene_entries(logs), agent.get_feature_builders(), agent.get_target_builders(),
                               cache_path=cache_path, force_cache_computation=False, progress=False)


def _fit_one_step(agent, dataset, **kwargs):
    return train_agent(agent, dataset, max_epochs=1, max_steps=1, batch_size=1, progress=False, **kwargs)


@pytest.mark.parametrize("setting, old, new, named", [
    ("cameras", ("cam_l0", "cam_f0", "cam_r0", "cam_b0"), ("cam_l0", "cam_f0", "cam_r0"),
     "cameras: cache ['cam_l0', 'cam_f0', 'cam_r0', 'cam_b0'], this config ['cam_l0', 'cam_f0', 'cam_r0']"),
    ("cameras", ("cam_l0", "cam_f0"), ("cam_f0", "cam_l0"), "cameras: cache ['cam_l0', 'cam_f0'], this config ['cam_f0', 'cam_l0']"),
    ("image_size", (32, 64), (32, 96), "image_size: cache [32, 64], this config [32, 96]"),
    ("camera_cache", "uint8", "jpeg", "camera_cache: cache uint8, this config jpeg"),
])
def test_a_cache_built_with_other_settings_is_refused_naming_the_differences(logs, tmp_path, setting, old, new, named):
    _cached_dataset(logs, WAJEPAAgent(SAMPLING, tiny_test_config(**{setting: old})), tmp_path / "cache")
    agent = WAJEPAAgent(SAMPLING, tiny_test_config(**{setting: new}))
    stale = _cached_dataset(logs, agent, tmp_path / "cache")  # reused, as NAVSIM reuses it: same file names
    with pytest.raises(CacheFingerprintError) as error:
        _fit_one_step(agent, stale)
    message = str(error.value)
    assert named in message and "training batch 0" in message and "force_cache_computation=true" in message


def test_a_builder_version_bump_refuses_the_caches_of_the_old_version(logs, tmp_path, monkeypatch):
    _cached_dataset(logs, WAJEPAAgent(SAMPLING, tiny_test_config()), tmp_path / "cache")
    monkeypatch.setattr(cache_fingerprint, "FEATURE_BUILDER_VERSION", cache_fingerprint.FEATURE_BUILDER_VERSION + 1)
    agent = WAJEPAAgent(SAMPLING, tiny_test_config())
    with pytest.raises(CacheFingerprintError, match="wa_jepa_feature cache .* builder_version: cache 1, this config 2"):
        _fit_one_step(agent, _cached_dataset(logs, agent, tmp_path / "cache"))


def test_a_cache_written_before_fingerprints_is_refused_and_says_to_rebuild(logs, tmp_path):
    agent = WAJEPAAgent(SAMPLING, tiny_test_config())
    _cached_dataset(logs, agent, tmp_path / "cache")
    for path in (tmp_path / "cache").rglob("wa_jepa_feature.gz"):  # what an older version wrote
        with gzip.open(path, "rb") as f:
            data = pickle.load(f)
        del data["wa_jepa_feature_fingerprint"]
        with gzip.open(path, "wb", compresslevel=1) as f:
            pickle.dump(data, f)
    with pytest.raises(CacheFingerprintError, match="has no 'wa_jepa_feature_fingerprint'.*written before.*rebuild"):
        _fit_one_step(agent, _cached_dataset(logs, agent, tmp_path / "cache"))


def test_a_matching_cache_trains_and_its_checkpoint_records_the_cameras(logs, tmp_path):
    cameras = ("cam_f0", "cam_l0", "cam_r0")
    agent = WAJEPAAgent(SAMPLING, tiny_test_config(cameras=cameras))
    dataset = _cached_dataset(logs, agent, tmp_path / "cache")
    _, trainer = _fit_one_step(agent, _cached_dataset(logs, agent, tmp_path / "cache"), output_dir=tmp_path / "run")
    assert trainer.global_step == 1 and len(dataset) > 0
    (checkpoint,) = (tmp_path / "run").rglob("*.ckpt")
    assert torch.load(checkpoint, weights_only=True)[CAMERAS_KEY] == list(cameras)


def test_an_agent_accepts_a_cache_that_differs_only_in_what_it_does_not_read(logs, tmp_path):
    """Other action statistics (the agent normalises the raw trajectory itself) and future frames an
    action-only agent never reads: recorded, not refused."""
    builder = WAJEPAAgent(SAMPLING, tiny_test_config(action_std=[5.0, 1.0, 0.1]))
    _cached_dataset(logs, builder, tmp_path / "cache")
    agent = WAJEPAAgent(SAMPLING, tiny_test_config(stage2_design="cascaded", future_objective="none"))
    _, trainer = _fit_one_step(agent, _cached_dataset(logs, agent, tmp_path / "cache"))
    assert trainer.global_step == 1
    (target,) = list((tmp_path / "cache").rglob("wa_jepa_target.gz"))[:1]
    with gzip.open(target, "rb") as f:
        recorded = decode_fingerprint(pickle.load(f)["wa_jepa_target_fingerprint"])
    assert recorded["action_std"] == [5.0, 1.0, 0.1] and recorded["future_cameras"] is True


def test_a_batch_of_mixed_fingerprints_names_each_difference_once():
    config = tiny_test_config()
    check = FingerprintCheck(target_settings(config), config)
    good = cache_fingerprint.encode_fingerprint(target_settings(config))
    other = cache_fingerprint.encode_fingerprint(target_settings(tiny_test_config(image_size=(32, 96))))
    check.check({check.key: torch.stack([good, good])}, "batch")
    with pytest.raises(CacheFingerprintError, match=r"image_size: cache \[32, 96\], this config \[32, 64\]\. rebuild"):
        check.check({check.key: torch.stack([good, other, other])}, "batch")
    with pytest.raises(CacheFingerprintError, match="not a \\[..., 2048\\] fingerprint"):
        check.check({check.key: torch.zeros(2, 16, dtype=torch.uint8)}, "batch")


def test_navsims_own_cache_files_carry_the_fingerprint(logs, tmp_path):
    """With the real devkit: NAVSIM's own dump/load of a builder's output keeps the fingerprint readable."""
    dataset = pytest.importorskip("navsim.planning.training.dataset", reason="the NAVSIM devkit is not installed")
    config = tiny_test_config()
    builder = WAJEPAAgent(SAMPLING, config).get_feature_builders()[0]
    features = builder.compute_features(logs.get_agent_input_from_token(logs.tokens[0]))
    dataset.dump_feature_target_to_pickle(tmp_path / f"{builder.get_unique_name()}.gz", features)
    loaded = dataset.load_feature_target_from_pickle(tmp_path / f"{builder.get_unique_name()}.gz")
    FingerprintCheck(cache_fingerprint.feature_settings(config), config).check(
        {k: v.unsqueeze(0) for k, v in loaded.items()}, "NAVSIM cache file")


def test_navsims_cache_only_training_refuses_a_stale_cache(logs, tmp_path):
    """With the real devkit: run_training's use_cache_without_dataset path (NAVSIM's CacheOnlyDataset and
    AgentLightningModule, the agent's callbacks in the Trainer) on a cache built for four cameras."""
    navsim_dataset = pytest.importorskip("navsim.planning.training.dataset", reason="the NAVSIM devkit is not installed")
    lightning_module = pytest.importorskip("navsim.planning.training.agent_lightning_module")
    import pytorch_lightning as pl

    _cached_dataset(logs, WAJEPAAgent(SAMPLING, tiny_test_config()), tmp_path / "cache")  # NAVSIM's cache layout
    agent = WAJEPAAgent(SAMPLING, tiny_test_config(cameras=("cam_l0", "cam_f0", "cam_r0")))
    dataset = navsim_dataset.CacheOnlyDataset(str(tmp_path / "cache"), agent.get_feature_builders(),
                                              agent.get_target_builders())
    trainer = pl.Trainer(max_steps=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, callbacks=agent.get_training_callbacks())
    loader = torch.utils.data.DataLoader(dataset, batch_size=1)
    with pytest.raises(CacheFingerprintError, match="cameras: cache .*'cam_b0'"):
        trainer.fit(lightning_module.AgentLightningModule(agent), loader)
