"""Replay consistency on cases whose answer is known: the expert's own actions, the same motion stripped of
its hand movement, and an instruction the motion does not serve."""

from __future__ import annotations

import numpy as np

from dreamfoca.data.recording import record_episode
from dreamfoca.eval.replay import ReplayJob, replay, replay_consistency
from dreamfoca.sim.env import TabletopEnv
from dreamfoca.sim.experts import ScriptedExpert
from dreamfoca.worldmodel.oracle import instruction_task

OWN = "put the red cube on the plate"
OTHER = "put the blue cube on the plate"


def _retargeted_expert_actions(source: str, seed: int, instruction: str) -> np.ndarray:
    """The actions an oracle video of `instruction` is made of: the expert on `source`'s layout, retargeted."""
    env = TabletopEnv(source, max_steps=200)
    env.reset_state(seed)
    env.retarget(instruction_task(source, instruction))
    agent = ScriptedExpert(env, seed + 1)
    actions = []
    while len(actions) < 200:
        a = agent.act()
        if agent.done:
            break
        actions.append(a)
        env.advance(a)
    env.close()
    return np.asarray(actions, np.float32)


def test_replay_passes_the_experts_motion_and_fails_a_motion_without_it():
    ep = record_episode(TabletopEnv("object_red_plate", max_steps=200), seed=5)
    assert ep.success and ep.instruction == OWN
    assert replay(ReplayJob("object_red_plate", 5, OWN, ep.action)).achieved
    still = ep.action.copy()
    still[:, :3] = 0.0  # the gripper opens and closes where it starts: nothing is moved
    assert not replay(ReplayJob("object_red_plate", 5, OWN, still)).achieved
    assert not replay(ReplayJob("object_red_plate", 5, OTHER, ep.action)).achieved  # the red cube is not blue
    late = ReplayJob("object_red_plate", 6, OWN, ep.action)  # another layout: the motion misses the cube
    assert not replay(late).achieved
    # a prompt variation on the same layout, as an oracle video of it would show it
    variation = _retargeted_expert_actions("object_red_plate", 5, OTHER)
    assert replay(ReplayJob("object_red_plate", 5, OTHER, variation)).achieved
    summary = replay_consistency([ReplayJob("object_red_plate", 5, OWN, ep.action),
                                  ReplayJob("object_red_plate", 5, OWN, still),
                                  ReplayJob("object_red_plate", 5, OTHER, variation)])
    assert summary["videos"] == 3 and summary["achieved"] == 2 and summary["share"] == round(2 / 3, 4)
    assert summary["per_instruction"] == {OTHER: {"videos": 1, "achieved": 1}, OWN: {"videos": 2, "achieved": 1}}
    assert summary["grasp_height_cm"]["videos"] == 3  # all three open the gripper, then close it


def test_the_grasp_height_is_where_the_replayed_hand_first_closes_after_opening():
    """The expert's replay closes where the recorded hand was when it first closed, down at the cube; the same
    commands without the hand's motion close at the start height; a gripper that never opens never grasps."""
    ep = record_episode(TabletopEnv("object_red_plate", max_steps=200), seed=5)
    grip = ep.action[:, 3]
    first_close = int(np.argmax((grip > 0) & (np.cumsum(grip <= 0) > 0)))
    expert = replay(ReplayJob("object_red_plate", 5, OWN, ep.action))
    assert expert.achieved and abs(expert.grasp_height - ep.state[first_close, 2]) < 1e-4
    assert expert.grasp_height < ep.state[0, 2] - 0.05  # the hand went down to the cube first
    still = ep.action.copy()
    still[:, :3] = 0.0
    idle = replay(ReplayJob("object_red_plate", 5, OWN, still))
    assert not idle.achieved and abs(idle.grasp_height - ep.state[0, 2]) < 0.005
    closed = ep.action.copy()
    closed[:, 3] = 1.0
    assert replay(ReplayJob("object_red_plate", 5, OWN, closed)).grasp_height is None
    summary = replay_consistency([ReplayJob("object_red_plate", 5, OWN, ep.action),
                                  ReplayJob("object_red_plate", 5, OWN, still),
                                  ReplayJob("object_red_plate", 5, OWN, closed)])
    heights = 100 * np.array([expert.grasp_height, idle.grasp_height])
    assert summary["grasp_height_cm"] == {"videos": 2, "mean": round(float(heights.mean()), 2),
                                          "std": round(float(heights.std(ddof=1)), 2)}


def test_an_interrupted_idm_training_resumes_to_the_uninterrupted_weights(tmp_path):
    """The IDM keeps a resume state like the policies do: a training stopped after its first resume state and
    started again with the same seed ends with exactly the weights of a run that was never stopped."""
    import torch
    from _configs import idm_cfg

    from dreamfoca.idm.model import InverseDynamics
    from dreamfoca.idm.train import train_idm
    from dreamfoca.policy.data import PolicyData
    from dreamfoca.training import Optimisation

    g = torch.Generator().manual_seed(0)
    n_ep, length = 3, 24
    starts = np.arange(n_ep) * length
    data = PolicyData(grids=torch.randn(n_ep * length, 2, 32, 8, 8, generator=g),
                      state=torch.randn(n_ep * length, 4, generator=g),
                      action=torch.randn(n_ep * length, 4, generator=g).clamp(-1, 1), roi=None, starts=starts,
                      ends=starts + length, instructions=["a", "b", "c"], task_ids=np.arange(n_ep))
    opt = Optimisation(steps=8, lr=1e-3, schedule="warmup_cosine", warmup=0.1, clip=1.0, fused=False,
                       checkpoint_every=3, log_every=1)

    def model() -> InverseDynamics:
        torch.manual_seed(1)
        return InverseDynamics(idm_cfg(horizon=4, hidden=32, layers=1))

    reference = model()
    train_idm(reference, data, opt, batch=4, seed=5, log=lambda _: None)

    class Stop(Exception):
        pass

    def stop_after_the_first_resume_state(line: str) -> None:
        if line.startswith("idm step 4 "):  # step 4 is logged after steps 0-4; the state of step 3 is on disk
            raise Stop

    state = tmp_path / "train_state.pt"
    try:
        train_idm(model(), data, opt, batch=4, seed=5, log=stop_after_the_first_resume_state, state_path=state)
    except Stop:
        pass
    assert torch.load(state, weights_only=False)["step"] == 3
    lines: list[str] = []
    resumed = model()
    losses = train_idm(resumed, data, opt, batch=4, seed=5, log=lines.append, state_path=state)
    assert any("resumed from" in ln and "at step 3" in ln for ln in lines) and len(losses) == 8
    for (name, a), b in zip(reference.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
