"""Tests for fasttd3.py: FastTD3 and FastTD3-FOCUS (Section 4.4, Appendix C.5).

Literal references first (the C51 projection as a loop over atoms, the clipped double-Q target, the actor
loss), then the FOCUS parts (L_div and L_cst reach pi_phi1 through the straight-through prompt and the
actor's loss; --preference off has no prompt path), then a short end-to-end run with its outputs, a resume
and the command line's errors.

Assignment markers: c51_projection, td3_focus_actor_loss.
"""
import dataclasses
import json
import math

import pytest
import torch

import fasttd3
from fasttd3 import FastTD3, TD3Config, c51_projection, clipped_double_q_target, td3_focus_actor_loss


# ==============================================================================================
# Literal references (python floats)
# ==============================================================================================

def c51_projection_literal(probs, reward, discount, support):
    """C51's projection (Bellemare et al. 2017, Algorithm 1), one transition and one atom at a time."""
    K, v_min, v_max = len(support), support[0], support[-1]
    dz = (v_max - v_min) / (K - 1)
    out = []
    for p, r, d in zip(probs, reward, discount):
        m = [0.0] * K
        for j in range(K):
            tz = min(max(r + d * support[j], v_min), v_max)
            b = (tz - v_min) / dz
            lo, hi = math.floor(b), math.ceil(b)
            if lo == hi:                       # T z_j lands on an atom: all of p_j goes there
                m[lo] += p[j]
            else:
                m[lo] += p[j] * (hi - b)
                m[hi] += p[j] * (b - lo)
        out.append(m)
    return out


@pytest.mark.c51_projection
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_c51_projection_matches_the_literal_loop(seed):
    """c51_projection equals C51's loop over atoms, for rewards that push atoms past both ends of the
    support (clipped), a terminal transition (discount 0: all mass at the reward) and a shift that lands
    every atom exactly on an atom."""
    g = torch.Generator().manual_seed(seed)
    K, B = 11, 6
    support = torch.linspace(-10.0, 10.0, K, dtype=torch.float64)
    probs = torch.rand(B, K, generator=g, dtype=torch.float64).softmax(-1)
    reward = torch.tensor([0.3, -7.5, 9.0, 2.0, 4.0, -1.7], dtype=torch.float64)
    discount = torch.tensor([0.99, 0.9, 0.95, 1.0, 0.0, 0.5], dtype=torch.float64)   # row 3: shift by 2 = one atom
    got = c51_projection(probs, reward, discount, support)
    want = c51_projection_literal(probs.tolist(), reward.tolist(), discount.tolist(), support.tolist())
    torch.testing.assert_close(got, torch.tensor(want, dtype=torch.float64), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(got.sum(-1), torch.ones(B, dtype=torch.float64))      # mass is kept
    assert got[4].argmax() == 7 and got[4].max() == pytest.approx(1.0)               # terminal: a point mass at r = 4
    # the mean of the projection is r + d * E[z] where nothing is clipped (row 5: -1.7 + 0.5 z stays in [-10, 10])
    torch.testing.assert_close((got[5] * support).sum(), reward[5] + discount[5] * (probs[5] * support).sum())


@pytest.mark.c51_projection
def test_clipped_double_q_target_takes_the_twin_with_the_lower_mean_row_by_row():
    """Per transition, the target is the projected distribution of the critic whose mean is lower."""
    support = torch.tensor([0.0, 1.0, 2.0])
    m1 = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])     # means 0 and 2
    m2 = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])     # means 1 and 1
    got = clipped_double_q_target(m1, m2, support)
    assert torch.equal(got[0], m1[0]) and torch.equal(got[1], m2[1])


@pytest.mark.td3_focus_actor_loss
def test_td3_focus_actor_loss_literal():
    """mean over states of -Q (one prompt each: q [B]), plus the weighted L_div and L_cst."""
    q = torch.tensor([1.0, 2.0, 3.0, 6.0])
    got = td3_focus_actor_loss(q, torch.tensor(-0.5), torch.tensor(0.25), 2.0, 4.0)
    want = sum(-x for x in q.flatten().tolist()) / 4 + 2.0 * -0.5 + 4.0 * 0.25
    assert got.item() == pytest.approx(want)


# ==============================================================================================
# The FOCUS parts
# ==============================================================================================

UNITS = [[0], [1, 2], [3]]


def small_agent(**kw):
    cfg = TD3Config(critic_hidden=32, actor_hidden=16, pref_hidden=16, num_atoms=21, **kw)
    torch.manual_seed(0)
    agent = FastTD3(5, 4, UNITS, cfg)
    g = torch.Generator().manual_seed(1)
    batch = {"obs": torch.randn(8, 5, generator=g), "next_obs": torch.randn(8, 5, generator=g),
             "action": torch.rand(8, 4, generator=g) * 2 - 1, "reward": torch.rand(8, generator=g),
             "discount": torch.ones(8)}
    agent.norm.update(batch["obs"])
    return agent, batch


def pref_grad(agent):
    return sum(p.grad.abs().sum().item() for p in agent.preference.parameters() if p.grad is not None)


def open_gate(agent):
    """The gate's EMAs as if Q had spread by 10: it stays 1 over the next update (0.99 * 10 > 1)."""
    agent.qnorm.hi.fill_(10.0)
    return agent


@pytest.mark.td3_focus_actor_loss
def test_l_div_and_l_cst_reach_the_preference_policy_through_the_straight_through_prompt(monkeypatch):
    """With the critic's values held at zero (no return to follow) and the gate open, the actor step's gradient
    on pi_phi1 comes from L_div and L_cst alone: it is there with their weights at 1, through the straight-through
    u (in the actor's input and in Eq. 3-4's indicators), and it is zero with both weights at 0."""
    for div_scale, cst_scale, reaches in ((1.0, 1.0, True), (1.0, 0.0, True), (0.0, 1.0, True), (0.0, 0.0, False)):
        agent, batch = small_agent(div_scale=div_scale, cst_scale=cst_scale)
        open_gate(agent)
        monkeypatch.setattr(agent.critic, "value", lambda logits: 0.0 * logits.sum(-1))
        m = agent.update_actor(batch, torch.Generator().manual_seed(2))
        assert {"L_div", "L_cst", "prompt_density"} <= m.keys()
        assert (pref_grad(agent) > 0) == reaches, (div_scale, cst_scale)
    # with u detached (no straight-through) L_div and L_cst leave pi_phi1 alone: the path is the estimator's
    import focus
    agent, batch = small_agent()
    open_gate(agent)
    monkeypatch.setattr(agent.critic, "value", lambda logits: 0.0 * logits.sum(-1))
    monkeypatch.setattr(focus, "straight_through_bernoulli",
                        lambda probs, generator=None: (torch.rand(probs.shape, generator=generator) < probs).float())
    agent.update_actor(batch, torch.Generator().manual_seed(2))
    assert pref_grad(agent) == 0


def test_the_gate_holds_l_div_and_l_cst_off_until_the_critic_values_spread(monkeypatch):
    """The gate: L_div and L_cst are weighed by min(1, P95 - P5) of Q at the actor's actions,
    EMAs as train.py's gate on the returns. Q the same in every state: the gate is 0, and the actor step leaves
    pi_phi1 alone; Q spread over thousands: the gate is 1, and L_div and L_cst reach pi_phi1 again."""
    for offsets, gate in ((torch.zeros(8), 0.0), (torch.arange(8.0) * 1000, 1.0)):
        agent, batch = small_agent()
        monkeypatch.setattr(agent.critic, "value", lambda logits, o=offsets: 0.0 * logits.sum(-1) + o)
        m = agent.update_actor(batch, torch.Generator().manual_seed(2))
        assert m["div_gate"] == pytest.approx(gate)
        assert (pref_grad(agent) > 0) == (gate > 0)
    assert not hasattr(small_agent(preference="off")[0], "qnorm")   # vanilla FastTD3: no gate, no EMAs


@pytest.mark.td3_focus_actor_loss
def test_the_return_reaches_the_preference_policy_too():
    """With L_div and L_cst off, -Q alone moves pi_phi1 (through the prompt in pi_phi2's input)."""
    agent, batch = small_agent(div_scale=0.0, cst_scale=0.0)
    agent.update_actor(batch, torch.Generator().manual_seed(2))
    assert pref_grad(agent) > 0


@pytest.mark.td3_focus_actor_loss
def test_the_policy_loss_evaluates_the_critics_at_one_action_per_state_the_first_prompts(monkeypatch):
    """FastTD3's -Q takes one action per state: pi_phi2(s, u) of the first of the N_c prompts, the actions of all
    N_c prompts going to L_div (and L_cst)."""
    agent, batch = small_agent()
    seen = {}
    critic_forward, div = agent.critic.forward, fasttd3.diversity_loss
    monkeypatch.setattr(agent.critic, "forward", lambda obs, action: (seen.__setitem__("q", action.detach()),
                                                                        critic_forward(obs, action))[1])
    monkeypatch.setattr(fasttd3, "diversity_loss", lambda mean, std, u, **kw: (seen.__setitem__("div", mean.detach()),
                                                                              div(mean, std, u, **kw))[1])
    agent.update_actor(batch, torch.Generator().manual_seed(2))
    assert seen["div"].shape == (agent.cfg.n_c, 8, 4) and seen["q"].shape == (8, 4)
    assert torch.equal(seen["q"], seen["div"][0])


def test_preference_off_has_no_prompt_path():
    """--preference off is vanilla FastTD3: no pi_phi1, an actor that reads the observation alone, no prompts
    when acting, and an actor step without L_div or L_cst."""
    agent, batch = small_agent(preference="off")
    assert not hasattr(agent, "preference")
    assert agent.actor.net[0].in_features == 5
    action, info = agent.act(batch["obs"], None)
    assert action.shape == (8, 4) and info == {}
    m = agent.update_actor(batch)
    assert "L_div" not in m and "prompt_density" not in m
    focus_agent, _ = small_agent()
    assert focus_agent.actor.net[0].in_features == 5 + 4


def test_exploration_noise_is_each_envs_own_and_actions_stay_in_the_box():
    agent, batch = small_agent(preference="off")
    std = torch.tensor([[0.0]] * 4 + [[0.4]] * 4)
    a, _ = agent.act(batch["obs"], std, torch.Generator().manual_seed(0))
    clean, _ = agent.act(batch["obs"], None)
    assert torch.equal(a[:4], clean[:4]) and not torch.equal(a[4:], clean[4:])
    assert a.abs().max() <= 1.0


def test_critic_step_lowers_its_loss_on_a_fixed_batch_and_the_target_follows():
    agent, batch = small_agent()
    before = [p.clone() for p in agent.target.parameters()]
    losses = [agent.update_critic(batch, torch.Generator().manual_seed(0))["critic_loss"] for _ in range(30)]
    assert losses[-1] < losses[0]
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.target.parameters()))


def test_obs_norm_matches_the_statistics_of_everything_seen():
    norm, g = fasttd3.ObsNorm(3), torch.Generator().manual_seed(0)
    xs = [torch.randn(n, 3, generator=g) * 3 + 1 for n in (5, 1, 7)]
    for x in xs:
        norm.update(x)
    allx = torch.cat(xs)
    torch.testing.assert_close(norm.mean, allx.mean(0))
    torch.testing.assert_close(norm.var, allx.var(0, unbiased=False))


# ==============================================================================================
# End to end
# ==============================================================================================

SMALL = ["--task", "cartpole_balance", "--num_envs", "2", "--batch_size", "32", "--learning_starts", "20",
         "--critic_hidden", "32", "--actor_hidden", "16", "--pref_hidden", "16", "--num_atoms", "21",
         "--episode_frames", "100", "--eval_episodes", "2", "--eval_every", "400", "--log_every", "200"]


@pytest.mark.end_to_end
def test_a_short_run_writes_every_output_and_resumes(tmp_path):
    """A short FastTD3-FOCUS run writes its config, metrics (losses, 2-episode evaluations), plots, video and a
    checkpoint that loads with weights_only=True, and --resume continues it to a larger budget."""
    d = tmp_path / "run"
    fasttd3.main(SMALL + ["--steps", "600", "--logdir", str(d)])
    rows = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["env_steps"] == 600 and len(rows[-1]["eval_returns"]) == 2
    assert any("critic_loss" in r and "L_div" in r for r in rows)
    assert json.loads((d / "config.json").read_text())["preference"] == "on"
    for name in ("learning_curve", "losses", "preferences_top8", "preferences_time"):
        assert (d / "plots" / f"{name}.png").is_file(), name
    assert (d / "videos" / "eval.mp4").is_file()
    ckpt = torch.load(d / "checkpoint.pt", weights_only=True)
    assert ckpt["counters"]["env_steps"] == 600
    with (d / "metrics.jsonl").open("a") as f:   # a line written after the checkpoint, as by a run that crashed
        f.write(json.dumps({"env_steps": 700, "wall_s": 1.0}) + "\n")
    fasttd3.main(["--resume", str(d), "--steps", "800"])
    rows = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
    frames = [r["env_steps"] for r in rows if "eval_returns" not in r]
    assert frames == sorted(frames) and 700 not in frames            # trimmed back to the checkpoint
    assert rows[-1]["env_steps"] == 800 and torch.load(d / "checkpoint.pt", weights_only=True)["counters"]["updates"] > \
        ckpt["counters"]["updates"]


@pytest.mark.parametrize("flags,message", [
    (["--task", "walker_wlak"], "did you mean walker_walk"),
    (["--preference", "maybe"], "--preference must be one of on|off"),
    (["--num_envs", "0"], "--num_envs must be >= 1"),
    (["--std_min", "0.5", "--std_max", "0.1"], "--std_min <= --std_max"),
    (["--resume", "nowhere"], "config.json"),
])
def test_bad_input_is_a_clear_error(flags, message, capsys):
    with pytest.raises(SystemExit) as e:
        fasttd3.main(flags)
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_a_corrupt_checkpoint_or_a_resume_that_changes_the_run_is_a_clear_error(tmp_path, capsys):
    d = tmp_path / "run"
    fasttd3.main(SMALL + ["--steps", "200", "--logdir", str(d), "--eval_episodes", "0"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        fasttd3.main(["--resume", str(d), "--steps", "400", "--num_envs", "3"])
    assert e.value.code == 2 and "keeps the run's --num_envs" in capsys.readouterr().err
    (d / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit) as e:
        fasttd3.main(["--resume", str(d), "--steps", "400"])
    assert e.value.code == 2 and "cannot be loaded" in capsys.readouterr().err


def test_resuming_a_run_of_an_older_fasttd3_with_a_removed_option_is_a_clear_error(tmp_path, capsys):
    """A config.json with a key this fasttd3.py does not have (an option since removed, as --div_gate): exit 2
    with a message that names the key, before anything is built."""
    d = tmp_path / "old"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({**dataclasses.asdict(fasttd3.TD3Config()), "div_gate": "off"}))
    with pytest.raises(SystemExit) as e:
        fasttd3.main(["--resume", str(d)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "unknown keys ['div_gate']" in err and "an older version's" in err
