"""The runtime `device` key: names checked against the machine before anything runs, and every model computing
wherever its inputs are (PyTorch's `meta` device stands in for a GPU: an op mixing a CPU tensor into a meta
computation raises, as it would on CUDA)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
import torch
from _configs import foca_cfg, idm_cfg, policy_cfg, video_cfg, vision_cfg

from dreamfoca.devices import DeviceError, resolve, to_device
from dreamfoca.idm.model import InverseDynamics
from dreamfoca.pipeline.cli import main
from dreamfoca.policy.configuration import Terms
from dreamfoca.policy.data import Batch, PolicyData
from dreamfoca.policy.losses import policy_losses
from dreamfoca.policy.model import VLA
from dreamfoca.vision.encoder import FrozenVision
from dreamfoca.vision.train import foreground_weight
from dreamfoca.worldmodel.model import Sampling, VideoModel
from dreamfoca.worldmodel.train import LatentEpisode, flow_loss, make_batch, rollout

META = torch.device("meta")


def test_device_names_resolve_against_this_machine():
    assert resolve("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve(None) == resolve("auto") and resolve("cpu") == torch.device("cpu")
    with pytest.raises(DeviceError, match=r"^device=cuda:99 but .*; set device="):  # no machine has 100 GPUs
        resolve("cuda:99")
    if not torch.cuda.is_available():
        with pytest.raises(DeviceError, match="torch sees no CUDA GPU here; set device=auto or device=cpu"):
            resolve("cuda")
    with pytest.raises(DeviceError, match="not one of auto, cpu, cuda or cuda:N"):
        resolve("tpu")


def test_the_runner_refuses_a_gpu_it_lacks_before_any_stage_runs(tmp_path, capsys):
    out = tmp_path / "outputs"
    assert main(["stage=demos", "profile=smoke", "device=cuda:99", f"outputs={out}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: device=cuda:99") and "device=" in err[0].split(";")[-1]
    assert not (out / "demos").exists()
    assert main(["stage=demos", "profile=smoke", "device=gpu", "dry_run=true", f"outputs={out}"]) == 2
    assert "device='gpu' must be auto, cpu, cuda or cuda:N" in capsys.readouterr().err


class _Pair(NamedTuple):
    x: torch.Tensor
    label: str


def test_to_device_moves_every_tensor_of_a_batch_and_nothing_else():
    batch = Batch(grids=torch.zeros(2, 2, 4, 2, 2), texts=["a", "b"], task_ids=torch.tensor([0, 1]),
                  state=None, actions=torch.zeros(2, 3, 4))
    moved = to_device((batch, {"k": torch.ones(1)}, _Pair(torch.ones(2), "p"), [torch.ones(1), 3]), META)
    b, d, pair, lst = moved
    assert isinstance(b, Batch) and b.grids.device == META and b.task_ids.device == META and b.actions.is_meta
    assert b.texts == ["a", "b"] and b.state is None and batch.grids.device.type == "cpu"  # the original stays
    assert d["k"].is_meta and isinstance(pair, _Pair) and pair.x.is_meta and pair.label == "p"
    assert lst[0].is_meta and lst[1] == 3


def _policy_data(n_ep: int = 6, length: int = 12) -> PolicyData:
    g = torch.Generator().manual_seed(0)
    n, starts = n_ep * length, np.arange(n_ep) * length
    return PolicyData(grids=torch.randn(n, 2, 32, 8, 8, generator=g), state=torch.randn(n, 4, generator=g),
                      action=torch.randn(n, 4, generator=g).clamp(-1, 1),
                      roi=torch.tensor([0.2, 0.2, 0.7, 0.7]).expand(n, 2, 4).clone(), starts=starts,
                      ends=starts + length, instructions=[f"task {i % 3}" for i in range(n_ep)],
                      task_ids=np.arange(n_ep) % 3)


def test_the_policy_trains_and_samples_wherever_its_batch_is():
    """Flow matching + FOCA's explicit term, backward, and Euler sampling, all on the meta device. (InfoNCE
    picks the rows with a negative by a data-dependent mask, which the meta device cannot evaluate.)"""
    foca = foca_cfg(n_exp=4, roi_grid=2, future_frames=1)
    model = VLA(policy_cfg("fm+exp", channels=32, chunk=8, hidden=32, heads=2, layers=1, expert_layers=1,
                           n_exp=4, roi_grid=2)).to(META)
    batch = to_device(_policy_data().sample(8, np.random.default_rng(0), 8, foca), META)
    losses = policy_losses(model, batch, Terms.parse("fm+exp"), foca)
    losses["total"].backward()
    assert {k: v.device for k, v in losses.items()} == {"fm": META, "exp": META, "total": META}
    assert all(p.grad is not None and p.grad.is_meta for p in model.parameters() if p.requires_grad)
    actions = model.sample_actions(batch.grids, batch.texts, batch.state, steps=2,
                                   generator=torch.Generator().manual_seed(1))
    assert actions.is_meta and actions.shape == (8, 8, 4)


def test_the_idm_trains_and_labels_wherever_its_frames_are():
    for objective in ("flow", "regression"):
        idm = InverseDynamics(idm_cfg(horizon=3, hidden=32, heads=2, layers=1, objective=objective)).to(META)
        pair = torch.zeros(4, 2, 2, idm.cfg.channels, 8, 8, device=META)
        loss = idm.loss(pair, torch.zeros(4, 3, 4, device=META), torch.ones(4, 3, dtype=torch.bool, device=META),
                        torch.zeros(4, 4, device=META))
        loss.backward()
        assert loss.is_meta and idm.predict(pair, steps=2, generator=torch.Generator().manual_seed(0)).is_meta


def test_the_video_model_trains_and_rolls_out_wherever_it_is():
    model = VideoModel(video_cfg(latent_channels=8, keyframes=2, stride=2, hidden=16, blocks=1, grid=4))
    g = torch.Generator().manual_seed(0)
    episodes = [LatentEpisode(torch.randn(9, 2, 8, 4, 4, generator=g), f"move {i}. context") for i in range(3)]
    batch = make_batch(episodes, model, 4, np.random.default_rng(0))
    model.to(META)
    loss = flow_loss(model, to_device(batch, META))
    loss.backward()
    assert loss.is_meta
    out = rollout(model, batch.z0.to(META), ["move 0", "move 1", "move 1", "move 2"], keyframes=3,
                  sampling=Sampling.euler(2))
    assert out.is_meta and out.shape == (4, 2, 4, 8, 4, 4)


def test_v_encodes_and_decodes_on_its_own_device():
    vision = FrozenVision(vision_cfg(image_size=32, channels=8, width=8)).to(META)
    images = torch.zeros(2, 3, 32, 32, device=META)
    grid = vision.encode(images)
    assert grid.is_meta and grid.shape == (2, 8, 4, 4) and vision.decode(grid).shape == (2, 3, 32, 32)
    assert foreground_weight(images, torch.zeros(3, 32, 32, device=META)).is_meta
    cpu = FrozenVision(vision_cfg(image_size=32, channels=8, width=8))
    frames = np.zeros((3, 32, 32, 3), np.uint8)
    assert cpu.encode_uint8(frames).device.type == "cpu"  # the feature cache stays on the CPU
