# A fasttd3.py run's learner and replay from its checkpoint, for the analysis scripts beside this file:
#   cfg, agent, replay, ck = load_run(Path(RUN_DIR))
import json, torch, fasttd3, envs


def load_run(run):
    """(TD3Config, FastTD3 with the checkpoint's weights, its TransitionReplay, the checkpoint dict) of RUN_DIR."""
    saved = json.loads((run / "config.json").read_text())
    cfg = fasttd3.TD3Config(**{k: v for k, v in saved.items() if k in fasttd3.TD3Config.__dataclass_fields__})
    e = envs.make_env(cfg.task); obs_dim, D, units = e.obs_shape[0], e.action_dim, e.control_units; e.close()
    agent = fasttd3.FastTD3(obs_dim, D, units, cfg)
    ck = torch.load(run / "checkpoint.pt", weights_only=True)
    # runs made before the gate on Q was the default have no gate EMAs (qnorm.lo, qnorm.hi): they start at 0
    missing, unexpected = agent.load_state_dict(ck["agent"], strict=False)
    assert not unexpected and set(missing) <= {"qnorm.lo", "qnorm.hi"}, (missing, unexpected)
    replay = fasttd3.TransitionReplay(cfg.num_envs, cfg.buffer_size, obs_dim, D)
    replay.load_state_dict(ck["replay"])
    return cfg, agent, replay, ck
