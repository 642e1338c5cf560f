"""Training entry point for FOCUS: Algorithm 1 of the paper, with acting, evaluation and checkpoints.

Paper: "FOCUS: High-Dimensional Model-Based RL via Focused Control Unit Sampling".
This file implements Algorithm 1 (the outer loop that alternates environment interaction
with world-model and behaviour learning). It is read top to bottom:

    1. Acting       the online posterior s_t and the planner's action a_t (lines 18-34), one episode's record
                    (the tiny preset collects with the policy alone and plans in evaluations: --collect, config.py)
    2. Plumbing     checkpoints, metrics.jsonl, pictures
    3. Algorithm 1  build the models, one update (lines 4-16), the training loop (lines 1-36), evaluation

The config (every hyperparameter a flag) is in config.py, the replay buffer in replay.py.

Borrowed from DreamerV3 (Hafner et al., 2023), not from the FOCUS paper:
  - the "train ratio" (replayed time steps trained on per environment step) as the knob that
    sets how many gradient updates happen per collected frame;
  - uniform replay of fixed-length windows, each window starting from the model's initial state;
  - the hyperparameters of the paper preset (the tiny preset departs where config.py says why).

Usage:
    python train.py --task humanoid_walk --config tiny
    python train.py --config paper --task dog_trot --device cuda
    python train.py --resume runs/humanoid_walk/20250101-120000
"""

import dataclasses
import difflib
import json
import math
import pickle
import signal
import statistics
import sys
import time
from pathlib import Path

import torch

import config
from config import parse_prior_logits, save_config
from replay import Replay


def task_error(task):
    """The task check that config.validate hands to us: None, or what is wrong with --task."""
    import envs   # imported here, so that `--help` and config errors come fast
    tasks = envs.list_tasks()
    if task not in tasks:
        close = difflib.get_close_matches(task, tasks, n=3)
        hint = f" did you mean {' or '.join(close)}?" if close else ""
        return f"--task {task!r} is not a DMC or MyoSuite task.{hint} valid tasks: {', '.join(sorted(tasks))}"
    if task in envs.MYO_TASKS and not envs.myosuite_available():
        return f"--task {task} is a MyoSuite task, and myosuite is not installed: {envs.MYO_INSTALL}"
    return None


def parse_args(argv=None):
    """config.parse_args with the task names of envs.py."""
    return config.parse_args(argv, check_task=task_error)


# =============================================================================================
# 1. Acting in the environment (Algorithm 1, lines 18-35)
# =============================================================================================

class Acting:
    """Keeps the online posteriors s_t ~ q(o_t) (line 21) of n episodes run side by side (n = 1 while
    collecting, the evaluation episodes in an evaluation) and asks the planner for their a_t (lines 22-32)."""

    def __init__(self, wm, planner, action_dim, device, n=1):
        self.wm, self.planner, self.action_dim, self.device, self.n = wm, planner, action_dim, device, n
        self.reset()

    def reset(self):
        self.state, self.prev_action = None, torch.zeros(self.n, self.action_dim, device=self.device)
        self.planner.reset()

    @torch.inference_mode()
    def __call__(self, obs, generator):
        """obs [n, ...] -> (actions [n, A] on the CPU, info of [n]-leading tensors)."""
        is_first = torch.full((self.n,), self.state is None, device=self.device)
        state = self.wm.rssm.initial(self.n) if self.state is None else self.state
        embed = self.wm.embed(obs.to(self.device))                                # [n, E]
        self.state, _ = self.wm.rssm.obs_step(state, self.prev_action, embed, is_first, generator)
        action, info = self.planner.act(self.state, generator)                   # [n, A]
        # diagnostics: the critic's value at the real states, for the value-calibration plot
        info["value"] = self.planner.agent.value(self.wm.rssm.feat(self.state))  # [n]
        self.prev_action = action
        return action.cpu(), info


class EpisodeRecorder:
    """Collects one episode in the replay format (section 3: row t holds what arrives with o_t)."""

    def __init__(self, obs, action_dim):
        self.rows = {"obs": [obs], "action": [torch.zeros(action_dim)], "reward": [0.0],
                     "is_first": [True], "cont": [1.0]}
        self.ret = 0.0
        self.values = []   # v(s_t) at the real states the agent acted from (none for random actions)
        self.ess = []      # SMC's effective sample size at each of those decisions (none for other planners)

    def add(self, obs, action, reward, discount, value=None, ess=None):
        for k, v in zip(("obs", "action", "reward", "is_first", "cont"), (obs, action, reward, False, discount)):
            self.rows[k].append(v)
        self.ret += reward
        if value is not None:
            self.values.append(value)
        if ess is not None:
            self.ess.append(ess)

    def planner_stats(self):
        """How greedy SMC's draw was over the episode: the median effective sample size 1 / sum_n w_n^2
        of its N_p particles' normalised weights (N_p = a uniform draw, i.e. the policy alone; 1 = one
        particle takes all the weight). None when no decision reported one."""
        return {"smc_ess": statistics.median(self.ess)} if self.ess else None

    def calibration(self, gamma, first=100):
        """Value calibration: the critic's mean v(s_t) over the episode's first `first` decisions,
        and the mean discounted return G_t = sum_k gamma^k r_{t+k+1} actually obtained from them.

        A critic that has learned the task's value makes the two agree. The sum stops at the
        episode's end: from decision 100 of a 500-decision DMC episode the missing tail weighs
        gamma^400 (2 % at gamma = 0.99). Returns None when the episode was not acted by the agent.
        """
        rewards, cont = self.rows["reward"], self.rows["cont"]
        n = min(first, len(self.values))
        if n == 0:
            return None
        G, returns = 0.0, [0.0] * len(rewards)
        for t in reversed(range(len(rewards) - 1)):          # G_t from the rewards that arrive after o_t
            G = rewards[t + 1] + gamma * cont[t + 1] * G
            returns[t] = G
        return {"calib_value": statistics.fmean(self.values[:n]), "calib_return": statistics.fmean(returns[:n])}

    def episode(self):
        r = self.rows
        return {"obs": torch.stack(r["obs"]), "action": torch.stack(r["action"]).float(),
                "reward": torch.tensor(r["reward"], dtype=torch.float32),
                "is_first": torch.tensor(r["is_first"]), "cont": torch.tensor(r["cont"], dtype=torch.float32)}


def evaluate(env, acting, generator, record=False, video_size=64):
    """Run one episode on each of the VecEnv's envs, side by side, with the planner (Algorithm 1 uses it
    for evaluation too): one batched plan for all of them per decision (acting has n = env.n).

    With record=True, the first episode also keeps the preference probabilities and the chosen
    prompt at every step (for Fig. 7, 8, 15 analogues) and the rendered frames (for the video).
    trace["success"] holds, for tasks whose info reports success (MyoSuite), 1.0 or 0.0 per episode:
    whether the task called its goal solved at the episode's last step. trace["ess"] holds SMC's
    effective sample size at every decision of every episode (empty for the other planners).
    """
    trace = {"probs": [], "prompt": [], "frames": [], "success": [], "ess": []}
    obs, acting_done = env.reset(), torch.zeros(env.n, dtype=torch.bool)
    returns, last_info = torch.zeros(env.n, dtype=torch.float64), [{} for _ in range(env.n)]
    acting.reset()
    while not acting_done.all():
        action, info = acting(obs, generator)
        if "ess" in info:
            trace["ess"] += info["ess"][~acting_done.to(info["ess"].device)].tolist()
        if record and not acting_done[0]:
            if "probs" in info:
                trace["probs"].append(info["probs"][0].cpu())
                trace["prompt"].append(info["prompt"][0].cpu())
            trace["frames"].append(env.envs[0].render(video_size))
        obs, reward, done, infos = env.step(action)
        returns += reward                                # float64, as the env sums its rewards
        for i in torch.nonzero(done & ~acting_done).flatten().tolist():
            last_info[i] = infos[i]
        acting_done = done
    for env_info in last_info:
        if "success" in env_info:  # MyoSuite: did the task report its goal solved at the last step?
            trace["success"].append(env_info["success"])
    return returns.tolist(), trace


# =============================================================================================
# 2. Plumbing: checkpoints, metrics and pictures (not part of the algorithm)
# =============================================================================================

class NonFiniteLoss(RuntimeError):
    """A loss or metric became NaN/inf: the run stops, keeping the last checkpoint as it is."""


def write_atomic(path, ckpt):
    """torch.save through a temp file and a rename: atomic on POSIX, so a crash mid-write leaves either the old
    checkpoint or the new one, never half of one."""
    tmp = Path(str(path) + ".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)


def read_safely(path, restore):
    """Load the checkpoint at `path` and hand it to restore(ckpt), whose result is returned; every way this
    can fail (no file, a truncated or foreign file, wrong sizes) becomes one clear error naming the file.

    weights_only=True: the file may hold tensors, numbers, strings, lists and dicts only. A checkpoint is code
    otherwise (pickle can call anything on load), and checkpoints get shared. It is loaded onto the CPU first:
    the replay stays there, and load_state_dict copies weights (and optimisers their state) onto the device
    of the parameters.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}: the run stopped before its first checkpoint")
    try:
        return restore(torch.load(path, map_location="cpu", weights_only=True))
    except pickle.UnpicklingError as e:   # what weights_only refuses: a pickled callable or class
        raise RuntimeError(f"checkpoint {path} cannot be loaded: it holds objects other than tensors, numbers, "
                           f"strings, lists and dicts, and loading those could run code; refused "
                           f"({str(e).splitlines()[0]})") from None
    except Exception as e:   # truncated file, wrong sizes, another project's file ...
        raise RuntimeError(f"checkpoint {path} cannot be loaded ({type(e).__name__}: {e})") from None


def save_checkpoint(path, wm, agent, replay, counters, generators):
    """Everything needed to continue the run."""
    ckpt = {
        "wm": wm.state_dict(), "wm_opt": wm.opt.state_dict(),
        "agent": agent.state_dict(), "actor_opt": agent.actor_opt.state_dict(),
        "critic_opt": agent.critic_opt.state_dict(), "replay": replay.state_dict(),
        "counters": dict(counters), "torch_rng": torch.get_rng_state(),
        "generators": {k: g.get_state() for k, g in generators.items()},
    }
    if torch.cuda.is_available():
        ckpt["cuda_rng"] = torch.cuda.get_rng_state_all()
    write_atomic(path, ckpt)


def load_checkpoint(path, wm, agent, replay, generators):
    """Restore what save_checkpoint wrote, in place; returns the counters."""
    def restore(ckpt):
        wm.load_state_dict(ckpt["wm"])
        wm.opt.load_state_dict(ckpt["wm_opt"])
        agent.load_state_dict(ckpt["agent"])
        agent.actor_opt.load_state_dict(ckpt["actor_opt"])
        agent.critic_opt.load_state_dict(ckpt["critic_opt"])
        replay.load_state_dict(ckpt["replay"])
        torch.set_rng_state(ckpt["torch_rng"])
        for k, g in generators.items():
            g.set_state(ckpt["generators"][k])
        if "cuda_rng" in ckpt and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ckpt["cuda_rng"])
        return ckpt["counters"]
    return read_safely(path, restore)


def read_metrics(path):
    """metrics.jsonl -> list of dicts (a torn last line, from a crash mid-write, is skipped)."""
    rows = []
    if Path(path).is_file():
        for line in Path(path).read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                pass
    return rows


def make_plots(logdir, unit_names, trace=None):
    """plots/learning_curve.png, plots/losses.png and, from an evaluation trace, the preference
    pictures (Fig. 7, 8, 15 analogues) and videos/eval.mp4 (Fig. 13 analogue)."""
    import plots
    logdir = Path(logdir)
    rows = read_metrics(logdir / "metrics.jsonl")
    curve = lambda key: ([r["env_steps"] for r in rows if key in r], [r[key] for r in rows if key in r])
    plot_learning_curve(rows, "planner", logdir / "plots" / "learning_curve.png")
    plots.line_plot({k: curve(k) for k in ("wm_recon", "wm_reward_nll", "wm_kl", "wm_loss")},
                    "World-model losses", "env frames", "loss", logdir / "plots" / "losses.png")
    # Is the critic learning? Its value at the real states the agent acted from, against the
    # discounted return those states actually led to (EpisodeRecorder.calibration), and the imagined
    # lambda-return it is trained on.
    calibration = {"critic v(s_t) at real states": curve("calib_value"),
                   "discounted return obtained from s_t": curve("calib_return"),
                   "imagined lambda-return (critic target)": curve("imag_return"),
                   "return scale S": curve("return_scale")}
    plots.line_plot(calibration,
                    "Value calibration (first 100 decisions of each training episode)", "env frames",
                    "value", logdir / "plots" / "value_calibration.png")
    policy = {"action std of pi_phi2, imagination": curve("action_std"),
              "action std at real states (step 0)": curve("action_std_start"),
              "|action mean| at real states (tanh; 1 = saturated)": curve("action_mean_abs_start"),
              "prompt density": curve("prompt_density")}
    if any("div_cst_gate" in r for r in rows):   # --div_cst_gate: the weight it gave L_div and L_cst
        policy["weight of L_div, L_cst (--div_cst_gate)"] = curve("div_cst_gate")
    # How greedy SMC's draw was: 1 = uniform (the policy alone), 1 / N_p = one particle takes all the weight.
    # Training episodes report it only when SMC collects (--collect planner); evaluations whenever SMC evaluates.
    ess_curves = {"smc_ess": "SMC effective sample size / N_p, training (episode median)",
                  "eval_smc_ess": "SMC effective sample size / N_p, evaluation (median)"}
    logged = [key for key in ess_curves if any(key in r for r in rows)]
    n_p = config.load_config(logdir / "config.json").n_p if logged else None
    for key in logged:
        label = ess_curves[key]
        frames, ess = curve(key)
        policy[label] = (frames, [e / n_p for e in ess])
    plots.line_plot(policy,
                    "Policy: action std, |mean|, share of units selected; SMC's effective sample size", "env frames", "",
                    logdir / "plots" / "policy.png")
    if trace:
        plot_trace(logdir, unit_names, trace)


def plot_learning_curve(rows, acting, path):
    """The training episodes' returns and the evaluations' (mean, shaded +- std over their episodes) against env
    frames, from metrics.jsonl rows; `acting` says in the legend who acts in the evaluations."""
    import plots
    evals = [r for r in rows if "eval_return_mean" in r]
    name = f"eval ({acting}, mean +- std of {len(evals[-1]['eval_returns'])} episodes)" if evals else f"eval ({acting})"
    band = ([r["env_steps"] for r in evals], [r["eval_return_mean"] - r["eval_return_std"] for r in evals],
            [r["eval_return_mean"] + r["eval_return_std"] for r in evals])
    episodes = [r for r in rows if "episode_return" in r]
    plots.line_plot({"train episode": ([r["env_steps"] for r in episodes], [r["episode_return"] for r in episodes]),
                     name: (band[0], [r["eval_return_mean"] for r in evals])},
                    "Episode return", "env frames", "return", path, bands={name: band})


def plot_trace(logdir, unit_names, trace):
    """From an evaluation trace (evaluate's, of its first episode): the preference pictures (Fig. 7, 15 and 8
    analogues) where there were prompts, and videos/eval.mp4 (Fig. 13 analogue) with the selected units."""
    import plots
    logdir = Path(logdir)
    if trace["prompt"]:
        prompt = torch.stack(trace["prompt"])                                   # [T, U] chosen prompts
        probs = torch.stack(trace["probs"])                                     # [T, U] pi_phi1(s_t)
        freq = prompt.mean(0)                                                   # [U] selection frequency
        top = freq.topk(min(8, len(unit_names))).indices.tolist()
        plots.bar_plot([unit_names[i] for i in top], [freq[i].item() for i in top],
                       "Most frequently selected control units (Fig. 7)", logdir / "plots" / "preferences_top8.png")
        plots.bar_plot(unit_names, freq.tolist(), "Selection frequency of every control unit (Fig. 15)",
                       logdir / "plots" / "preferences_all.png", highlight=set(top))
        plots.heatmap(probs[:100], unit_names, "Bernoulli probabilities over the first 100 steps (Fig. 8)",
                      "step", logdir / "plots" / "preferences_time.png")
    if trace["frames"]:
        selected = trace["prompt"] or [None] * len(trace["frames"])
        frames = [plots.prompt_panel(f, unit_names, s.tolist(), height=256) if s is not None else f
                  for f, s in zip(trace["frames"], selected)]
        plots.write_video(frames, logdir / "videos" / "eval.mp4")


# =============================================================================================
# 3. Algorithm 1: the training loop
# =============================================================================================

def env_options(cfg):
    """The make_env arguments that come from the config (everything but task and seed)."""
    return dict(obs=cfg.obs, action_repeat=cfg.action_repeat, size=cfg.size, units=cfg.units,
                max_frames=cfg.episode_frames)


def build(cfg, env):
    """World model and FOCUS agent for `env`, on cfg.device."""
    from focus import Focus
    from world_model import WorldModel
    device = torch.device(cfg.device)
    prior = parse_prior_logits(cfg.prior_logits)
    unknown = sorted(set(prior) - set(env.unit_names))
    if unknown:
        raise ValueError(f"--prior_logits names {unknown} are not control units of {cfg.task}; "
                         f"valid names: {', '.join(env.unit_names)}")
    prior_logits = [prior.get(name, 0.0) for name in env.unit_names]
    wm = WorldModel(env.obs_shape, env.action_dim, cfg).to(device)
    agent = Focus(wm.rssm.feat_dim, env.action_dim, env.control_units, cfg, prior_logits).to(device)
    # (the optimisers were created with the modules; .to() moves parameters in place, so they still match)
    return wm, agent


def update(cfg, wm, agent, replay, generators, device):
    """One pass of Algorithm 1 lines 4-16: a world-model step (Eq. 8), then an actor-critic step (Eq. 5)."""
    batch = replay.sample(cfg.batch_size, cfg.batch_length, generators["cpu"])
    batch = {k: v.to(device) for k, v in batch.items()}
    t0 = time.perf_counter()
    post, metrics = wm.update(batch)                                   # lines 5-6
    t1 = time.perf_counter()
    metrics.update(agent.update(wm, post, generators["model"]))       # lines 7-16
    t2 = time.perf_counter()
    for k, v in metrics.items():
        if isinstance(v, float) and not math.isfinite(v):
            raise NonFiniteLoss(f"{k} became {v}")
    metrics["ms_wm_update"], metrics["ms_ac_update"] = 1000 * (t1 - t0), 1000 * (t2 - t1)
    return metrics


def mean_metrics(history):
    """Average a list of metric dicts; list-valued metrics (per-unit frequencies) elementwise."""
    out = {}
    for k in history[0]:
        vals = [h[k] for h in history if k in h]
        out[k] = ([sum(x) / len(vals) for x in zip(*vals)] if isinstance(vals[0], list) else sum(vals) / len(vals))
    return out


class RunLog:
    """metrics.jsonl: one line every log_every frames (and one per evaluation), each the mean of every update's
    metrics and of every finished episode's numbers since the line before, with the counters and speed."""

    def __init__(self, path, counters, replay, log_every):
        self.file, self.counters, self.replay, self.log_every = open(path, "a"), counters, replay, log_every
        self.updates, self.returns, self.calibration, self.planner_stats = [], [], [], []
        self.session_start, self.start_steps = time.time(), counters["env_steps"]
        self.start_wall = self.session_start - counters["wall_s"]     # wall_s counts over resumes
        self.last = (time.time(), counters["env_steps"])

    def episode(self, rec, gamma):
        """A finished episode: its return, value calibration and SMC statistics go into the next line."""
        self.returns.append(rec.ret)
        for out, numbers in ((self.calibration, rec.calibration(gamma)), (self.planner_stats, rec.planner_stats())):
            if numbers:
                out.append(numbers)

    def write(self, extra=None):
        c, now = self.counters, time.time()
        row = {"step": c["updates"], "env_steps": c["env_steps"], "wall_s": now - self.start_wall,
               "fps": (c["env_steps"] - self.last[1]) / max(now - self.last[0], 1e-9),
               "fps_run": (c["env_steps"] - self.start_steps) / max(now - self.session_start, 1e-9),
               "episodes": c["episodes"], "replay_steps": len(self.replay),
               "threads": torch.get_num_threads()}   # torch threads: 1 beside another run, 2 alone (bench.py)
        if self.updates:
            row.update(mean_metrics(self.updates))
            row["updates_per_s"] = len(self.updates) / max(now - self.last[0], 1e-9)
        if self.returns:
            row["episode_return"] = sum(self.returns) / len(self.returns)
        for numbers in (self.calibration, self.planner_stats):
            if numbers:
                row.update(mean_metrics(numbers))
        row.update(extra or {})
        self.file.write(json.dumps(row) + "\n")
        self.file.flush()
        for numbers in (self.updates, self.returns, self.calibration, self.planner_stats):
            numbers.clear()
        # the next periodic line at the next multiple of log_every (not log_every after this line, which
        # would drift the grid by every evaluation line and by the first line's frame 2)
        c["next_log"] = (c["env_steps"] // self.log_every + 1) * self.log_every
        self.last = (now, c["env_steps"])

    def write_if_due(self):
        if self.counters["env_steps"] >= self.counters["next_log"]:
            self.write()


def setup(cfg, resume):
    """Algorithm 1 line 1: the run's generators, models and replay buffer, new or from DIR/checkpoint.pt; the
    directory with config.json. -> (wm, agent, replay, counters, generators, unit names)."""
    import envs
    logdir, device = Path(cfg.logdir), torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    # NOTE (not in the paper): acting draws from a generator of its own, so that the learner's random numbers
    # (imagination starts, prompts, actions and latents) do not depend on who acts: a run with planning and one
    # without then differ only through the data they collect (results/sweep.md measured how far random numbers
    # alone move a run). Evaluations draw from a fresh generator each (eval_generator).
    generators = {"cpu": torch.Generator().manual_seed(cfg.seed),                  # replay, random actions
                  "model": torch.Generator(device=device).manual_seed(cfg.seed + 1),  # the learner's imagination
                  "act": torch.Generator(device=device).manual_seed(cfg.seed + 3)}    # collecting
    probe = envs.make_env(cfg.task, seed=cfg.seed, **env_options(cfg))   # sizes and unit names for build()
    try:
        wm, agent = build(cfg, probe)
    except ValueError as e:      # e.g. --prior_logits names that are not control units of this task
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    finally:
        probe.close()
    replay = Replay(cfg.replay_capacity)
    counters = {"env_steps": 0, "episodes": 0, "updates": 0, "updates_due": 0.0, "wall_s": 0.0,
                "next_log": 0, "next_eval": cfg.eval_every}
    if resume:
        try:
            counters = load_checkpoint(logdir / "checkpoint.pt", wm, agent, replay, generators)
        except (FileNotFoundError, RuntimeError) as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2)
        # lines written after the checkpoint describe frames that will now be collected again
        rows = [r for r in read_metrics(logdir / "metrics.jsonl") if r["env_steps"] <= counters["env_steps"]]
        (logdir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        print(f"resumed {logdir} at {counters['env_steps']} env frames, {counters['updates']} updates")
    logdir.mkdir(parents=True, exist_ok=True)
    save_config(cfg, logdir / "config.json")
    return wm, agent, replay, counters, generators, probe.unit_names


def train(cfg, resume=False):
    import envs
    from tqdm import tqdm
    from planner import make_planner
    logdir, device = Path(cfg.logdir), torch.device(cfg.device)
    wm, agent, replay, counters, generators, unit_names = setup(cfg, resume)
    # NOTE (not in the paper): the training env is seeded by (seed, episodes so far), so a resumed run
    # continues with fresh, reproducible episodes (a simulator state cannot be saved mid-episode).
    env = envs.make_env(cfg.task, seed=cfg.seed * 100_003 + counters["episodes"], **env_options(cfg))
    # who collects (--collect): the policy alone (tiny, a NOTE in config.py) or the planner (Algorithm 1 line 18)
    collector = make_planner(cfg if cfg.collect == "planner" else dataclasses.replace(cfg, planner="policy"), wm, agent)
    acting = Acting(wm, collector, env.action_dim, device)
    runlog = RunLog(logdir / "metrics.jsonl", counters, replay, cfg.log_every)
    safe = dict(counters)            # counters as of the last finished episode (what a checkpoint keeps)
    last_ckpt, latest = time.time(), None
    bar = tqdm(total=cfg.steps, initial=counters["env_steps"], unit="frame", dynamic_ncols=True,
               desc=f"{cfg.task} {cfg.planner}" + (" (collecting: policy)" if cfg.collect == "policy" else ""))

    def checkpoint():
        safe["wall_s"] = time.time() - runlog.start_wall
        save_checkpoint(logdir / "checkpoint.pt", wm, agent, replay, safe, generators)

    # ===================================== Algorithm 1 =====================================
    try:
        # line 1: the prefill is made of whole random episodes; the agent acts from the first episode
        # that starts after `prefill` frames
        obs = env.reset()
        rec, prefill_over = EpisodeRecorder(obs, env.action_dim), counters["env_steps"] >= cfg.prefill
        while counters["env_steps"] < cfg.steps:
            # ---- lines 20-33: act (random actions during the prefill) ----
            value = ess = None
            if prefill_over:
                action, act_info = acting(obs[None], generators["act"])
                action, value = action[0], act_info["value"][0].item()
                ess = act_info["ess"][0].item() if "ess" in act_info else None
            else:
                action = torch.rand(env.action_dim, generator=generators["cpu"]) * 2 - 1
            obs, reward, done, info = env.step(action)
            rec.add(obs, action, reward, info["discount"], value, ess)
            counters["env_steps"] += cfg.action_repeat
            bar.update(cfg.action_repeat)

            # ---- lines 3-17: train_ratio replayed steps per env frame ----
            # NOTE (not in the paper): Algorithm 1 alternates C updates (lines 3-17) with one whole episode
            # (lines 19-34). We interleave them as DreamerV3 does: after every env step, as many updates as the
            # train ratio has made due, so that one knob sets the updates per frame and the policy that collects
            # is never more than one step behind. (The buffer must hold at least one window of T rows.)
            if counters["env_steps"] > cfg.prefill and len(replay) >= cfg.batch_length:
                counters["updates_due"] += cfg.action_repeat * cfg.train_ratio / (cfg.batch_size * cfg.batch_length)
                while counters["updates_due"] >= 1:
                    latest = update(cfg, wm, agent, replay, generators, device)
                    runlog.updates.append(latest)
                    counters["updates"] += 1
                    counters["updates_due"] -= 1

            # ---- line 35: the finished episode goes into the replay buffer; line 19: the next one ----
            if done:
                replay.add_episode(rec.episode())
                counters["episodes"] += 1
                runlog.episode(rec, cfg.gamma)
                bar.set_postfix(ret=f"{rec.ret:.1f}", **({"wm": f"{latest['wm_loss']:.2f}",
                                "actor": f"{latest['actor_loss']:.2f}"} if latest else {}))
                obs = env.reset()
                rec, prefill_over = EpisodeRecorder(obs, env.action_dim), counters["env_steps"] >= cfg.prefill
                acting.reset()
                # between episodes: an evaluation every eval_every frames, a checkpoint every checkpoint_every_s
                if cfg.eval_episodes and counters["next_eval"] <= counters["env_steps"] < cfg.steps:
                    runlog.write_if_due()   # the training line first: its fps leaves out the evaluation
                    result = run_eval(cfg, wm, agent)
                    while counters["next_eval"] <= counters["env_steps"]:
                        counters["next_eval"] += cfg.eval_every
                    bar.write(f"[{counters['env_steps']} frames] eval return {result['eval_return_mean']:.1f}")
                    runlog.write(result)
                safe = dict(counters)
                if time.time() - last_ckpt > cfg.checkpoint_every_s:
                    checkpoint()
                    last_ckpt = time.time()
            # after the episode's bookkeeping, so that an episode ending on this frame is in this frame's line
            runlog.write_if_due()
        # ==================================== the plumbing =====================================
        # ---- the end: final evaluation with pictures, final checkpoint ----
        bar.close()
        safe = dict(counters)
        final = run_eval(cfg, wm, agent, record=True)
        trace = final.pop("trace")
        runlog.write(final)
        checkpoint()
        runlog.file.close()
        make_plots(logdir, unit_names, trace)
        print(f"done: {counters['env_steps']} env frames, {counters['updates']} updates, "
              f"{time.time() - runlog.start_wall:.0f} s; eval return {final['eval_return_mean']:.1f}; outputs in {logdir}")
        return final
    except KeyboardInterrupt:
        bar.close()
        checkpoint()   # counters of the last finished episode: the unfinished one is collected again
        print(f"\ninterrupted: checkpoint written to {logdir / 'checkpoint.pt'} at {safe['env_steps']} env frames; "
              f"continue with: python train.py --resume {logdir}", file=sys.stderr)
        raise SystemExit(130)
    except NonFiniteLoss as e:
        bar.close()
        kept = logdir / "checkpoint.pt"
        where = f"the last good checkpoint {kept} is kept" if kept.is_file() else "no checkpoint had been written yet"
        print(f"\nstopping: {e} at {counters['env_steps']} env frames (update {counters['updates']}); {where}",
              file=sys.stderr)
        raise SystemExit(1)


def eval_seeds(seed, n):
    """The env seeds of a run's n evaluation episodes, one env each, apart from the training envs' seeds
    (seed * 100_003 + episode): seed + 10_000 * (i + 1) for episode i, the same at every evaluation."""
    return [seed + 10_000 * (i + 1) for i in range(n)]


def eval_generator(cfg):
    """The random numbers of one evaluation: a fresh generator, the same for every evaluation of a run and for
    `train.py --eval DIR`, which so reproduces a run's final evaluation (with the same --eval_episodes).

    NOTE (not in the paper): evaluations draw nothing from the generators that training uses, so a run learns
    the same whatever --eval_every, --eval_episodes or its evaluation's planner; and a run that collects with the
    policy (--collect policy) trains exactly as one with --planner policy, its evaluations with the planner
    measuring planning on the same training."""
    return torch.Generator(device=cfg.device).manual_seed(cfg.seed + 2)


def run_eval(cfg, wm, agent, record=False):
    """Evaluation episodes with the planner, on their own env and random numbers (eval_generator; the same
    every time: comparable)."""
    import envs
    from planner import make_planner
    n = max(cfg.eval_episodes, 1)
    env = envs.make_vec_env(cfg.task, eval_seeds(cfg.seed, n), **env_options(cfg))
    acting = Acting(wm, make_planner(cfg, wm, agent), env.action_dim, torch.device(cfg.device), n=n)
    try:
        returns, trace = evaluate(env, acting, eval_generator(cfg), record=record)
    finally:
        env.close()  # frees the simulator and its rendering contexts
    out = {"eval_return_mean": statistics.fmean(returns), "eval_return_std": statistics.pstdev(returns),
           "eval_returns": returns}
    successes = trace.pop("success")
    if successes:  # tasks that report success (MyoSuite): the share of episodes that ended solved
        out["eval_success_rate"] = statistics.fmean(successes)
    ess = trace.pop("ess")
    if ess:        # SMC: how greedy its draw was at evaluation, the median over every decision (N_p = uniform)
        out["eval_smc_ess"] = statistics.median(ess)
    if record:
        out["trace"] = trace
    return out


def load_trained(cfg, run_dir):
    """(env, world model, agent) with the weights of DIR/checkpoint.pt, built for cfg; a missing or corrupt
    checkpoint is an error message and exit code 2. The env (seed cfg.seed) is the caller's to close."""
    import envs
    env = envs.make_env(cfg.task, seed=cfg.seed, **env_options(cfg))
    wm, agent = build(cfg, env)
    try:
        load_checkpoint(Path(run_dir) / "checkpoint.pt", wm, agent, Replay(cfg.replay_capacity),
                        {"cpu": torch.Generator(), "model": torch.Generator(device=cfg.device)})
    except (FileNotFoundError, RuntimeError) as e:
        env.close()
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    return env, wm, agent


def eval_saved_run(cfg, run_dir):
    """`python train.py --eval DIR`: evaluate DIR's checkpoint, redraw its plots, write eval.json."""
    env, wm, agent = load_trained(cfg, run_dir)
    result = run_eval(cfg, wm, agent, record=True)
    make_plots(run_dir, env.unit_names, result.pop("trace"))
    (Path(run_dir) / "eval.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"eval return {result['eval_return_mean']:.1f} +- {result['eval_return_std']:.1f} "
          f"over {len(result['eval_returns'])} episodes; plots and video in {run_dir}")
    return result


def main(argv=None):
    cfg, args = parse_args(argv)
    if args.eval:
        return eval_saved_run(cfg, args.eval)
    if args.resume and not (Path(args.resume) / "checkpoint.pt").is_file():
        print(f"error: no checkpoint.pt in {args.resume}: nothing to resume", file=sys.stderr)
        raise SystemExit(2)
    return train(cfg, resume=bool(args.resume))


def stop_like_ctrl_c():
    """SIGINT and SIGTERM (a plain `kill`) both stop training the way Ctrl-C does: a checkpoint of the last
    finished episode, then exit code 130. Set explicitly because a run started in the background
    (`nohup python train.py ... &`) inherits SIGINT ignored, and Python then installs no Ctrl-C handler."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, interrupt)


if __name__ == "__main__":
    stop_like_ctrl_c()   # here, not in main(): tests call main() inside pytest's own process
    main()
