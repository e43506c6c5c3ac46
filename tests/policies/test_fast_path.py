"""The per-decision fast path acts exactly as the generic route it replaces (docs/experiments/decision_time.md).

`TXLController.__call__` runs the folder's processors fused (`processor_txl.FusedProcessors`) in inference mode;
`TXLController.pipeline_call` is the same decision through LeRobot's generic pipelines, the reference. Fed the
golden episodes' raw vectors (tests/policies/golden), both give the same command at every step, for every shipped
folder as saved and with the acting overrides the benchmark uses; and the rewritten per-step pieces (the online
cleaner, the chunk votes' ring) give the same bits as the code they replace, kept here as the reference.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from policy_helpers import REPO

from armdata.cleaning import CleaningStats, OnlineCleaner
from armdata.constants import OBS_STATE

GOLDEN = REPO / "tests" / "policies" / "golden"
CASES = [("grasp", {}), ("path_planning", {}), ("path_planning", {"shield": False}), ("path_planning_ensemble", {})]


def _golden_raws(name: str) -> np.ndarray:
    from safetensors.numpy import load_file

    return load_file(str(GOLDEN / f"{name}.safetensors"))["raw"]


@pytest.mark.parametrize("name,overrides", CASES, ids=[f"{n}{'-' + str(o) if o else ''}" for n, o in CASES])
def test_fused_route_gives_the_pipeline_commands_and_states(name, overrides):
    from policies.txl.controller import TXLController

    folder = REPO / "pretrained" / name
    fast, ref = TXLController(folder, overrides=overrides), TXLController(folder, overrides=overrides)
    assert fast.fused is not None, "the shipped folders' pipelines are the ones FusedProcessors knows"
    raws = _golden_raws(name)
    for episode in range(2):  # the second after a reset: the cleaner and every acting step start afresh
        fast.reset()
        ref.reset()
        for t, raw in enumerate(raws):
            got, want = fast(raw), ref.pipeline_call(raw)
            assert got.dtype == want.dtype == np.int64 and got.shape == want.shape
            assert np.array_equal(got, want), f"{name} {overrides} episode {episode} step {t}: {got} != {want}"


def test_fused_batch_is_the_preprocessors_batch():
    from policies.txl.controller import TXLController

    folder = REPO / "pretrained" / "path_planning"
    a, b = TXLController(folder), TXLController(folder)
    raws = _golden_raws("path_planning").copy()
    raws[5, :4] = np.nan  # dropped readings: the cleaner holds the last valid ones
    for raw in raws:
        x, y = a.fused.batch(raw)[OBS_STATE], b.pre(b.observation(raw))[OBS_STATE]
        assert x.shape == y.shape and x.shape[0] == 1
        assert x.dtype == y.dtype == torch.float32 and torch.equal(x, y)
    a.pre.reset()  # the pipeline's reset resets the fused path's cleaner (it is the clean step's own)
    b.pre.reset()
    assert torch.equal(a.fused.batch(raws[0])[OBS_STATE], b.pre(b.observation(raws[0]))[OBS_STATE])


def test_recording_output_keeps_the_commands():
    from policies.txl.controller import TXLController

    folder = REPO / "pretrained" / "grasp"
    rec, ref = TXLController(folder), TXLController(folder)
    rec.keep_output = True
    for raw in _golden_raws("grasp")[:20]:
        assert np.array_equal(rec(raw), ref.pipeline_call(raw))
        kind, probs = rec.output()
        assert kind == "command_probs" and len(probs) == 7 and all(abs(p.sum() - 1) < 1e-4 for p in probs)


def test_fused_postprocessor_checks_bins_as_the_pipeline_does():
    from policies.txl.controller import TXLController

    ctrl = TXLController(REPO / "pretrained" / "grasp")
    good = torch.tensor([[0, 1, 2, 3, 4, 5, 1]])
    assert ctrl.command(good).tolist() == ctrl.post(good)[0].tolist()
    for bad in (torch.tensor([[0, 1, 2, 3, 4, 11, 1]]), torch.tensor([[0, 1, 2, 3, 4, 5, -1]]),
                torch.tensor([[0, 1, 2, 3, 4, 5]]), torch.tensor([[0.0] * 7])):
        with pytest.raises(ValueError) as fused:
            ctrl.command(bad)
        with pytest.raises(ValueError) as generic:
            ctrl.post(bad)
        assert str(fused.value).split(",")[0] == str(generic.value).split(",")[0]


def test_other_pipelines_run_generically():
    from lerobot.processor import RenameObservationsProcessorStep

    from policies.txl.controller import TXLController

    ctrl = TXLController(REPO / "pretrained" / "grasp")
    ctrl.pre.steps[0] = RenameObservationsProcessorStep(rename_map={"observation.x": "observation.y"})
    from policies.txl.processor_txl import FusedProcessors

    assert FusedProcessors.of(ctrl.pre, ctrl.post, ctrl.policy.config) is None


def _reference_online(stats: CleaningStats, last: np.ndarray, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The online cleaner as it was written before its buffers: (new last valid readings, cleaned state)."""
    x = stats._mark_outliers(raw[stats.keep].astype(np.float64))
    last = np.where(~np.isnan(x), x, last)
    return last, stats._normalise(last.copy())


@pytest.mark.parametrize("outliers", ["clip", "drop", "keep"])
def test_online_cleaner_gives_the_reference_bits(outliers):
    d = json.loads((REPO / "pretrained" / "path_planning" / "policy_preprocessor.json").read_text())
    cleaning = next(s["config"]["cleaning"] for s in d["steps"] if s.get("registry_name") == "txl_clean_sensors")
    stats = CleaningStats.from_dict(dict(cleaning, outliers=outliers))
    online, rng, n = OnlineCleaner(stats), np.random.default_rng(0), len(stats.names_in)
    for _ in range(5):
        online.reset()
        last = stats.median.copy()
        for _ in range(60):
            raw = rng.normal(0.3, 1.0, n).astype(np.float32)
            raw[rng.random(n) < 0.2] = np.nan
            got = online(raw)
            last, want = _reference_online(stats, last, raw)
            assert got.dtype == want.dtype == np.float32 and got.tobytes() == want.tobytes()


def _reference_chunks(votes, logits, cfg):
    """ChunkEnsembler as it was written before its ring: the votes shifted every step."""
    from policies.txl.heads import head_log_probs

    nvec, k = cfg.action_nvec, cfg.chunk
    C, B = sum(nvec), logits.size(0)
    p = head_log_probs(logits.view(B, k, C), nvec).exp()
    w = torch.exp(-cfg.chunk_decay * torch.arange(k, dtype=logits.dtype))
    if votes is None:
        votes = (torch.zeros_like(p), torch.zeros(B, k, dtype=p.dtype))
    acc, wsum = votes[0] + w[:, None] * p, votes[1] + w
    now = acc[:, 0] / wsum[:, :1]
    votes = (torch.cat([acc[:, 1:], torch.zeros_like(acc[:, :1])], 1),
             torch.cat([wsum[:, 1:], torch.zeros_like(wsum[:, :1])], 1))
    return votes, now.clamp_min(1e-30).log()


@pytest.mark.parametrize("decay", [0.0, 0.3])
def test_chunk_votes_ring_gives_the_reference_bits(decay):
    import dataclasses

    from policy_helpers import tiny_policy_config

    from policies.txl.acting import ChunkEnsembler

    cfg = dataclasses.replace(tiny_policy_config(chunk=4), chunk_decay=decay)
    ens, gen = ChunkEnsembler(), torch.Generator().manual_seed(0)
    for _ in range(3):
        ens.reset()
        votes = None
        for _ in range(11):
            logits = torch.randn(2, cfg.chunk * sum(cfg.action_nvec), generator=gen)
            votes, want = _reference_chunks(votes, logits, cfg)
            assert torch.equal(ens(logits, cfg), want)


def test_a_camera_policy_folder_takes_the_fused_route_too(tmp_path):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from policy_helpers import RAW_NAMES, synthetic_episodes, tiny_policy_config

    from armdata.actions import ActionConfig, CommandCodec
    from armdata.cleaning import CleaningConfig, fit_cleaning
    from armdata.constants import OBS_IMAGES
    from policies.txl import TXLPolicy
    from policies.txl.controller import TXLController
    from policies.txl.folder import save_policy_folder
    from policies.txl.processor_txl import make_txl_pre_post_processors

    H = W = 16
    cfg = tiny_policy_config(cameras=["front"])
    cfg.input_features[f"{OBS_IMAGES}.front"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, H, W))
    raws = synthetic_episodes(3)
    stats, _ = fit_cleaning(CleaningConfig(), raws, RAW_NAMES)
    torch.manual_seed(0)
    policy = TXLPolicy(cfg)
    pre, post = make_txl_pre_post_processors(cfg, cleaning=stats, codec=CommandCodec(ActionConfig()))
    save_policy_folder(tmp_path / "cam", policy, pre, post)
    fast, ref = TXLController(tmp_path / "cam"), TXLController(tmp_path / "cam")
    assert fast.fused is not None and fast.cameras == ["front"]
    rng = np.random.default_rng(0)
    for raw in raws[0][:15]:
        frames = {"front": rng.integers(0, 256, (H, W, 3), dtype=np.uint8)}
        assert np.array_equal(fast(raw, frames), ref.pipeline_call(raw, frames))
