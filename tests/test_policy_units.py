"""Policy components against independent reference computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _configs import FOCA, foca_cfg, policy_cfg, vision_cfg

from dreamfoca.eval.stats import wilson_interval
from dreamfoca.policy.configuration import Terms
from dreamfoca.policy.data import Batch
from dreamfoca.policy.flow import euler_sample, noisy_chunk, sample_rho
from dreamfoca.policy.foca import future_indices, geometric_pmf, info_nce, region_pool, roi_align, sample_future_offsets
from dreamfoca.policy.losses import policy_losses
from dreamfoca.policy.model import VLA, PolicyConfig

TINY = policy_cfg("fm+exp+imp", hidden=32, heads=2, layers=2, expert_layers=1, n_exp=4, roi_grid=2)


def _inputs(b: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 2, 32, 8, 8, generator=g), ["put the red cube on the plate"] * b


def test_isolation_mask_blocks_exp_imp_gradients_both_ways():
    torch.manual_seed(0)
    model = VLA(TINY)
    grids, texts = _inputs()
    captured = {}

    def grab(name):
        def hook(module, args, out):
            out.retain_grad()
            captured[name] = out
        return hook

    # r_exp's input depends on exp_tokens (+ W_exp); r_imp's input is W_imp(Pool V): hook the two inputs
    model.imp_from_v.register_forward_hook(grab("imp_in"))
    model.exp_from_v.register_forward_hook(grab("exp_in"))
    ctx = model.context(grids, texts)
    # random read-outs: a plain sum of LayerNorm outputs has an (analytically) zero gradient everywhere
    g = torch.Generator().manual_seed(1)
    probe_exp = torch.randn(ctx.exp.shape, generator=g)
    probe_imp = torch.randn(ctx.imp.shape, generator=g)
    (ctx.exp * probe_exp).sum().backward(retain_graph=True)
    assert captured["imp_in"].grad is None or torch.count_nonzero(captured["imp_in"].grad) == 0
    assert torch.count_nonzero(captured["exp_in"].grad) > 0  # r_exp does depend on its own input
    captured["exp_in"].grad = None
    captured["imp_in"].grad = None
    (ctx.imp * probe_imp).sum().backward()
    assert captured["exp_in"].grad is None or torch.count_nonzero(captured["exp_in"].grad) == 0
    assert torch.count_nonzero(captured["imp_in"].grad) > 0


def test_foca_tokens_leave_the_base_prefix_outputs_unchanged():
    torch.manual_seed(0)
    base = VLA(policy_cfg(hidden=32, heads=2, layers=2, expert_layers=1))
    foca = VLA(TINY)
    foca.load_state_dict(base.state_dict(), strict=False)
    grids, texts = _inputs()
    n_prefix = TINY.text_len + TINY.image_tokens
    a = base.context(grids, texts).tokens
    b = foca.context(grids, texts).tokens[:, :n_prefix]
    assert torch.allclose(a, b, atol=1e-5)


def _reference_info_nce_rows(z, y, tasks, temp) -> list[float]:
    def cos(a, b):
        return float(a @ b / (a.norm() * b.norm()))
    rows = []
    for i in range(len(z)):
        allowed = [j for j in range(len(z)) if j == i or tasks[j] != tasks[i]]
        denom = sum(math.exp(cos(z[i], y[j]) / temp) for j in allowed)
        rows.append(-(cos(z[i], y[i]) / temp - math.log(denom)))
    return rows


def test_info_nce_matches_hand_computation_and_ignores_same_task_rows():
    z = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [-1.0, 0.5]])
    y = torch.tensor([[0.8, 0.2], [0.1, 0.9], [0.5, 0.6], [0.3, -0.7]])
    tasks = torch.tensor([0, 1, 0, 2])
    temp = 0.5
    rows = _reference_info_nce_rows(z, y, tasks, temp)
    assert float(info_nce(z, y, tasks, temp)) == pytest.approx(np.mean(rows), rel=1e-5)
    # row 2 shares row 0's task: moving row 2's future target leaves row 0's term exactly as it was
    y2 = y.clone()
    y2[2] = torch.tensor([5.0, -3.0])
    rows2 = _reference_info_nce_rows(z, y2, tasks, temp)
    assert rows2[0] == pytest.approx(rows[0], rel=1e-9)
    assert float(info_nce(z, y2, tasks, temp)) == pytest.approx(np.mean(rows2), rel=1e-5)
    # and a plain InfoNCE that used row 2 as row 0's negative would differ
    plain = -(torch.log_softmax(torch.nn.functional.normalize(z, dim=-1) @
                                torch.nn.functional.normalize(y, dim=-1).T / temp, dim=1).diagonal()).mean()
    assert float(plain) != pytest.approx(np.mean(rows), rel=1e-3)


def test_info_nce_without_negatives_is_zero():
    z, y = torch.randn(3, 4), torch.randn(3, 4)
    assert float(info_nce(z, y, torch.zeros(3, dtype=torch.long), 0.1)) == 0.0


def test_future_offsets_follow_the_truncated_geometric_pmf():
    gamma, k_max, n = 0.8, 10, 40000
    k = sample_future_offsets(np.random.default_rng(0), n, gamma, k_max)
    observed = np.bincount(k, minlength=k_max + 1)[1:]
    expected = n * geometric_pmf(gamma, k_max)
    chi2 = float(((observed - expected) ** 2 / expected).sum())
    assert chi2 < 21.67  # chi-square 99th percentile, 9 degrees of freedom
    assert k.min() >= 1 and k.max() <= k_max
    # hand check of the pmf: P(1) = (1-γ) / (1-γ^k_max)
    assert geometric_pmf(gamma, k_max)[0] == pytest.approx((1 - gamma) / (1 - gamma ** k_max))


def test_future_indices_clip_to_the_episode_end():
    idx = future_indices(np.array([0, 8]), np.array([3, 3]), np.array([9, 9]), frames=3)
    assert idx.tolist() == [[3, 6, 9], [9, 9, 9]]


def test_region_targets_match_a_direct_computation():
    grid = torch.arange(2 * 8 * 8, dtype=torch.float32).view(1, 2, 8, 8)
    box = torch.tensor([[0.25, 0.5, 0.5, 1.0]])  # columns 2-3, rows 4-7
    pooled = region_pool(grid, box)
    assert torch.allclose(pooled, grid[0, :, 4:8, 2:4].mean(dim=(1, 2))[None])
    # RoIAlign at bin centres of a 2x2 grid inside the box: bilinear at (x, y) = centres in cell units - 0.5
    out = roi_align(grid, box, 2)  # (1, 4, C)
    xs = [0.25 * 8 + (0.5 + j) / 2 * 2 - 0.5 for j in range(2)]
    ys = [0.5 * 8 + (0.5 + i) / 2 * 4 - 0.5 for i in range(2)]

    def bilinear(ch, x, y):
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        fx, fy = x - x0, y - y0
        g = grid[0, ch]
        return ((1 - fx) * (1 - fy) * g[y0, x0] + fx * (1 - fy) * g[y0, x0 + 1] + (1 - fx) * fy * g[y0 + 1, x0]
                + fx * fy * g[y0 + 1, x0 + 1])
    want = torch.tensor([[bilinear(ch, x, y) for ch in range(2)] for y in ys for x in xs])
    assert torch.allclose(out[0], want, atol=1e-4)
    # an empty box means: the whole image
    assert torch.allclose(region_pool(grid, torch.zeros(1, 4)), grid.mean(dim=(2, 3)))


def test_euler_sampler_recovers_a_target_under_the_exact_velocity_field():
    target = torch.tensor([[0.3, -0.7, 1.2, 0.0]])

    def velocity(x, rho):  # the exact conditional velocity toward a fixed target: (a - x) / (1 - ρ)
        return (target - x) / (1 - rho[:, None])
    out = euler_sample(velocity, (1, 4), steps=10, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(out, target, atol=1e-5)


def test_flow_matching_training_recovers_a_linear_target():
    """A tiny VLA learns action = W · (pooled feature) for random scenes, then samples it from noise."""
    torch.manual_seed(0)
    cfg = policy_cfg(hidden=32, heads=2, layers=1, expert_layers=1, chunk=2)
    model = VLA(cfg)
    w = torch.randn(32, 4) * 0.3
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(1)
    for _ in range(500):
        grids = torch.randn(64, 2, 32, 8, 8, generator=gen) * 0.5 + torch.randn(64, 1, 32, 1, 1, generator=gen)
        a = (grids[:, 0].mean(dim=(-2, -1)) @ w)[:, None].expand(-1, 2, -1)
        batch = Batch(grids=grids, texts=["reach"] * 64, task_ids=torch.zeros(64, dtype=torch.long),
                      state=torch.zeros(64, 4), actions=a, action_valid=torch.ones(64, 2, dtype=torch.bool))
        loss = policy_losses(model, batch, frozenset({"fm"}), None)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    grids = torch.randn(16, 2, 32, 8, 8, generator=gen) * 0.5 + torch.randn(16, 1, 32, 1, 1, generator=gen)
    truth = grids[:, 0].mean(dim=(-2, -1)) @ w
    pred = model.sample_actions(grids, ["reach"] * 16, torch.zeros(16, 4), steps=10,
                                generator=torch.Generator().manual_seed(2))[:, 0]
    spread = truth.std()
    assert float((pred - truth).abs().mean()) < 0.25 * float(spread)


def test_beta_schedule_favours_noisy_inputs():
    torch.manual_seed(0)
    rho = sample_rho(20000)
    assert 0.0 <= float(rho.min()) and float(rho.max()) <= 0.999
    # u ~ Beta(1.5, 1): E[u] = 0.6, so E[ρ] = 0.999 · 0.4
    assert float(rho.mean()) == pytest.approx(0.999 * 0.4, abs=0.01)
    x, v = noisy_chunk(torch.ones(2, 3, 4), torch.tensor([1.0, 0.0]), torch.zeros(2, 3, 4))
    assert torch.equal(x[0], torch.ones(3, 4)) and torch.equal(x[1], torch.zeros(3, 4))
    assert torch.equal(v, torch.ones(2, 3, 4))


def test_vision_encoder_gets_no_gradient_from_policy_losses():
    from dreamfoca.vision.encoder import FrozenVision
    vision = FrozenVision(vision_cfg())
    for p in vision.parameters():
        p.requires_grad_(False)
    images = torch.rand(4, 3, 64, 64)
    grids = torch.stack([vision.encode(images), vision.encode(images.flip(-1))], dim=1)
    assert not grids.requires_grad
    model = VLA(TINY)
    batch = Batch(grids=grids, texts=["put the red cube on the plate", "reach the blue cube"] * 2,
                  task_ids=torch.tensor([0, 1, 0, 1]), state=torch.zeros(4, 4), actions=torch.zeros(4, 8, 4),
                  action_valid=torch.ones(4, 8, dtype=torch.bool), future_grids=grids[:, None],
                  future_boxes=torch.tensor([0.1, 0.1, 0.6, 0.6]).expand(4, 1, 2, 4))
    losses = policy_losses(model, batch, frozenset({"fm", "exp", "imp"}), FOCA)
    losses["total"].backward()
    assert all(p.grad is None for p in vision.parameters())
    assert all(math.isfinite(float(v.detach())) for v in losses.values())
    assert model.exp_tokens.grad is not None and model.imp_out.weight.grad is not None


def test_parse_losses_rejects_unknown_terms():
    terms = Terms.parse("fm+exp+imp")
    assert terms == {"fm", "exp", "imp"} and terms.foca and terms.label == "exp+fm+imp"
    assert not Terms.parse("fm").foca and Terms.parse(" imp ").implicit and not Terms.parse("imp").explicit
    with pytest.raises(ValueError, match="unknown terms"):
        Terms.parse("fm+future")


def test_wilson_interval_matches_reference_values():
    lo, hi = wilson_interval(8, 10)  # standard reference: 0.4902, 0.9433
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-3)


def test_tokenize_hashes_words_pads_and_marks_valid_positions():
    import zlib

    from dreamfoca.policy.text import tokenize

    ids, valid = tokenize(["Put the RED cube", "", "a " * 20], vocab=1024, max_len=8)
    expected = [1 + zlib.crc32(w.encode()) % 1023 for w in ("put", "the", "red", "cube")]
    assert ids[0].tolist() == expected + [0] * 4 and valid[0].tolist() == [True] * 4 + [False] * 4
    assert ids[1, 0] == 1 + zlib.crc32(b"<empty>") % 1023 and valid[1].sum() == 1  # never an all-padding row
    assert valid[2].all() and ids.shape == (3, 8)  # truncated to max_len


def test_training_optimizer_is_fused_adamw_with_the_reference_update():
    """The loop's fused AdamW must take the same steps as the textbook per-tensor AdamW it replaced."""
    from dreamfoca.policy.train import policy_optimisation
    from dreamfoca.training import Optimisation, make_optimizer

    torch.manual_seed(0)
    model, reference = VLA(TINY), VLA(TINY)
    reference.load_state_dict(model.state_dict())
    start = [p.detach().clone() for p in model.parameters()]
    spec = Optimisation(**{**vars(policy_optimisation(3, 1e-2)), "weight_decay": 0.1})
    fused = make_optimizer(list(model.parameters()), spec)
    plain = torch.optim.AdamW(reference.parameters(), lr=spec.lr, weight_decay=spec.weight_decay, foreach=False)
    assert fused.defaults["fused"] is True
    g = torch.Generator().manual_seed(2)
    for _ in range(3):
        grads = [torch.randn(p.shape, generator=g) for p in model.parameters()]
        for opt, net in ((fused, model), (plain, reference)):
            for p, grad in zip(net.parameters(), grads, strict=True):
                p.grad = grad.clone()
            opt.step()
    moved = max((p - p0).abs().max().item() for p, p0 in zip(model.parameters(), start, strict=True))
    diff = max((a - b).abs().max().item() for a, b in zip(model.parameters(), reference.parameters(), strict=True))
    assert moved > 1e-2  # three steps of lr 1e-2 moved the weights
    assert diff < 1e-6   # and fused and per-tensor AdamW moved them identically


def test_policy_config_takes_foca_sizes_from_the_config_and_only_for_enabled_terms():
    from dreamfoca.pipeline.config import load_config, parse_cli

    cfg, _ = load_config(parse_cli(["foca.n_exp=4", "foca.exp_width=48"]))
    full = PolicyConfig.for_terms(cfg, Terms.parse("fm+exp+imp"))
    base = PolicyConfig.for_terms(cfg, Terms.parse("fm"))
    assert (full.n_exp, full.exp_width, full.implicit) == (4, 48, True)
    assert full.sequence_length == base.sequence_length + 4 + 2  # + r_exp + one r_imp per view
    imp_only = PolicyConfig.for_terms(cfg, Terms.parse("fm+imp"))
    assert (imp_only.n_exp, imp_only.implicit) == (0, True)
    assert base.n_exp == 0 and not base.implicit and base.exp_width is None
    assert full.terms == {"fm", "exp", "imp"} and imp_only.terms == {"fm", "imp"} and base.terms == {"fm"}


def _rows(lengths: list[int], row_steps: int = 1, sample_stride: int = 1):
    from dreamfoca.policy.data import PolicyData

    n = sum(lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return PolicyData(grids=torch.arange(n, dtype=torch.float32).view(n, 1, 1, 1, 1).expand(n, 2, 1, 1, 1),
                      state=torch.zeros(n, 4), action=torch.zeros(n, 4), roi=None, starts=starts,
                      ends=starts + np.asarray(lengths), instructions=[f"t{i}" for i in range(len(lengths))],
                      task_ids=np.arange(len(lengths)), row_steps=row_steps, sample_stride=sample_stride)


def test_plain_sampling_is_uniform_over_frames_as_before():
    """Stride 1 and no future: the same draws as sampling an episode by length, then a frame in it."""
    from dreamfoca.policy.data import sample_frames

    data = _rows([7, 3, 12, 5])
    ep, t = sample_frames(data, 500, np.random.default_rng(4))
    rng = np.random.default_rng(4)
    ref_ep = np.searchsorted(data.ends, rng.integers(0, data.frames, 500), side="right")
    ref_t = data.starts[ref_ep] + (rng.random(500) * (data.ends[ref_ep] - data.starts[ref_ep])).astype(np.int64)
    assert np.array_equal(ep, ref_ep) and np.array_equal(t, ref_t)


def test_held_frame_rows_start_samples_only_on_their_own_frames():
    from dreamfoca.policy.data import sample_frames

    data = _rows([9, 4, 6], sample_stride=2)
    ep, t = sample_frames(data, 4000, np.random.default_rng(0))
    offsets = t - data.starts[ep]
    assert set(np.unique(offsets % 2)) == {0} and (t < data.ends[ep]).all()
    # every keyframe row is drawn, equally often: 5 + 2 + 3 of them
    counts = np.bincount(t, minlength=data.frames)
    keyrows = np.concatenate([np.arange(s, e, 2) for s, e in zip(data.starts, data.ends, strict=True)])
    assert (counts[keyrows] > 0).all() and counts.sum() == counts[keyrows].sum()
    assert counts[keyrows].min() > 0.6 * 4000 / len(keyrows)


def test_future_frames_are_strictly_later_and_k_counts_control_steps():
    from dreamfoca.policy.data import sample_batch

    for row_steps in (1, 2):
        data = _rows([6, 2, 11], row_steps=row_steps)
        future = foca_cfg(gamma=0.5, k_max=4, future_frames=1)
        b = sample_batch(data, 3000, np.random.default_rng(1), chunk=4, future=future)
        t = b.grids[:, 0, 0, 0, 0].long()
        fut = b.future_grids[:, 0, 0, 0, 0, 0].long()
        assert (fut > t).all()  # t+ > t, also at an episode's end
        gap = (fut - t).numpy()
        ends = np.array([data.ends[np.searchsorted(data.ends, x, side="right")] for x in t.numpy()])
        free = (t.numpy() + 4 // row_steps) < ends - 1  # far enough from the end that nothing is clipped
        # k in 1..4 control steps -> at most 4 rows at 10 Hz, at most 2 at 5 Hz
        assert gap.max() <= 4 // row_steps and gap[free].max() == 4 // row_steps
