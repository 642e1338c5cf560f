"""Tests for envs.py on real DeepMind Control tasks (cheap ones where the task does not matter)."""

import os
import subprocess
import sys
from pathlib import Path

import dm_env
import pytest
import torch
from dm_control import suite
from dm_control.rl.control import PhysicsError

import envs


def random_actions(n, action_dim, seed=0):
    """n uniform actions in [-1, 1] from their own generator, so tests do not share random state."""
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, action_dim, generator=g) * 2 - 1  # (n, A)


# ---------------------------------------------------------------------------------------------
# Task names and construction
# ---------------------------------------------------------------------------------------------


def test_list_tasks():
    tasks = envs.list_tasks()
    assert tasks == sorted(tasks)
    assert len(tasks) == len(set(tasks)) == len(suite.ALL_TASKS) + len(envs.MYO_TASKS)
    assert set(envs.MYO_TASKS) == {"myo_key_turn_hard", "myo_pen_twirl_hard", "myo_pose_hard"}
    for name in ["humanoid_walk", "ball_in_cup_catch", "dog_trot", "point_mass_easy",
                 "cartpole_swingup_sparse", "humanoid_CMU_run", "quadruped_walk"]:
        assert name in tasks


def test_unknown_task_lists_close_matches():
    with pytest.raises(ValueError) as err:
        envs.make_env("humanoid_wlak")
    message = str(err.value)
    assert "humanoid_walk" in message and "list_tasks" in message
    with pytest.raises(ValueError, match="list_tasks"):
        envs.make_env("ball_in_cup")  # a domain, not a task


@pytest.mark.parametrize("kwargs", [
    dict(obs="rgb"), dict(action_repeat=0), dict(action_repeat=1.5), dict(size=0),
    dict(units="limb"), dict(task="no_such_task"),
])
def test_bad_arguments_fail_before_anything_is_created(monkeypatch, kwargs):
    def load(*args, **kw):
        raise AssertionError("suite.load called before the arguments were validated")
    monkeypatch.setattr(envs.suite, "load", load)
    with pytest.raises(ValueError):
        envs.make_env(**{"task": "cartpole_balance", **kwargs})


@pytest.mark.parametrize("task, action_dim", [
    ("humanoid_walk", 21), ("dog_trot", 38), ("walker_walk", 6), ("cheetah_run", 6), ("quadruped_walk", 12),
])
def test_action_dims(task, action_dim):
    env = envs.make_env(task)
    assert env.action_dim == action_dim
    assert len(env.action_names) == action_dim and all(isinstance(n, str) and n for n in env.action_names)
    # Default units: one control unit per action dimension, named like the actuator.
    assert env.control_units == [[i] for i in range(action_dim)]
    assert env.unit_names == env.action_names
    obs = env.reset()
    assert obs.shape == env.obs_shape


# ---------------------------------------------------------------------------------------------
# Observations
# ---------------------------------------------------------------------------------------------


def test_humanoid_state_obs():
    env = envs.make_env("humanoid_walk")
    assert env.obs_shape == (67,) and env.task == "humanoid_walk" and env.action_repeat == 2
    assert env.action_names[:3] == ["abdomen_y", "abdomen_z", "abdomen_x"]
    obs = env.reset()
    assert type(obs) is torch.Tensor and obs.dtype == torch.float32 and obs.shape == (67,)
    obs, reward, done, info = env.step(torch.zeros(21))
    assert type(obs) is torch.Tensor and obs.dtype == torch.float32 and obs.shape == (67,)
    assert type(reward) is float and done is False
    assert info == {"discount": 1.0, "physics_error": False}
    # The flat vector is the observation dict in observation_spec() order.
    raw = env.dmc.task.get_observation(env.dmc.physics)
    assert env.obs_keys == list(env.dmc.observation_spec().keys())
    expected = torch.cat([torch.as_tensor(raw[k], dtype=torch.float32).reshape(-1) for k in env.obs_keys])
    assert torch.equal(obs, expected)
    assert obs[21] == float(raw["head_height"])  # joint_angles (21) come first, then head_height


def test_pixel_obs():
    env = envs.make_env("cartpole_balance", obs="pixels", size=64)
    assert env.obs_shape == (3, 64, 64)
    obs = env.reset()
    assert type(obs) is torch.Tensor and obs.dtype == torch.uint8 and obs.shape == (3, 64, 64)
    assert obs.float().std() > 1.0  # an actual picture, not a blank buffer
    obs, _, _, _ = env.step(torch.zeros(1))
    assert obs.dtype == torch.uint8 and obs.shape == (3, 64, 64)
    image = env.render()
    assert type(image) is torch.Tensor and image.dtype == torch.uint8 and image.shape == (64, 64, 3)
    # the observation: each pixel the rounded mean of a 2 x 2 block of the image at twice the side (same camera)
    big = env.render(128).float()
    for i in range(64):
        for j in range(0, 64, 7):
            block = big[2 * i:2 * i + 2, 2 * j:2 * j + 2].reshape(4, 3).mean(0)
            assert torch.equal(obs[:, i, j], block.round().to(torch.uint8)), (i, j)
    assert env.render(32).shape == (32, 32, 3)
    assert env.render(700).shape == (700, 700, 3)  # larger than MuJoCo's 640x480 offscreen buffer


def test_images_are_rendered_without_shadows_reflections_and_skybox():
    """Pixels and videos: the scene without shadows, reflections, skybox and multisampling (RENDER_FLAGS,
    RENDER_OFFSAMPLES: the fast setting), which differs from dm_control's default image; the same state gives the
    same image every time."""
    env = envs.make_env("walker_walk", obs="pixels", size=64, seed=3)
    assert env.dmc.physics.model.vis.quality.offsamples == envs.RENDER_OFFSAMPLES == 0
    obs = env.reset()
    default = envs.supersampled(lambda side: torch.as_tensor(env.dmc.physics.render(side, side, camera_id=0).copy()), 64)
    assert not torch.equal(obs, default)
    assert (obs.float() - default.float()).abs().mean() > 5            # the sky and the floor's mirror image
    assert torch.equal(obs, envs.supersampled(env.render, 64)) and torch.equal(env.render(), env.render())
    again = envs.make_env("walker_walk", obs="pixels", size=64, seed=3).reset()
    assert torch.equal(obs, again)                                      # the same seed, the same image


def test_scene_renderer_draws_what_the_pixel_observations_show():
    """envs.scene_renderer (MyoSuite's images) applies the same scene settings as the DMC pixel observations: on a
    DMC model it draws the observation's image, and a renderer without them does not."""
    import mujoco
    env = envs.make_env("walker_walk", obs="pixels", size=64, seed=3)
    obs = env.reset()
    physics = env.dmc.physics
    def draw(renderer):
        renderer.update_scene(physics.data.ptr, camera=env.camera)
        return torch.as_tensor(renderer.render())
    renderer = envs.scene_renderer(physics.model.ptr, 128)
    for _ in range(2):                                                   # the flags survive update_scene
        assert torch.equal(envs.supersampled(lambda side: draw(renderer), 64), obs)
    plain = mujoco.Renderer(physics.model.ptr, 128, 128)                # MuJoCo's scene defaults
    assert not torch.equal(envs.supersampled(lambda side: draw(plain), 64), obs)
    renderer.close(), plain.close()


def test_quadruped_renders_from_camera_2():
    env = envs.make_env("quadruped_walk", obs="pixels", size=64)
    obs = env.reset()
    assert env.camera == 2
    render = lambda cam: lambda side: torch.as_tensor(
        env.dmc.physics.render(side, side, camera_id=cam, render_flag_overrides=envs.RENDER_FLAGS).copy())
    camera0, camera2 = (envs.supersampled(render(cam), 64) for cam in (0, 2))
    assert torch.equal(obs, camera2) and not torch.equal(obs, camera0)
    assert envs.make_env("cartpole_balance").camera == 0


# ---------------------------------------------------------------------------------------------
# Actions
# ---------------------------------------------------------------------------------------------


def test_wrong_action_shape_names_expected_shape():
    env = envs.make_env("humanoid_walk")
    env.reset()
    with pytest.raises(ValueError) as err:
        env.step(torch.zeros(20))
    assert "(21,)" in str(err.value) and "(20,)" in str(err.value)
    with pytest.raises(ValueError, match=r"\(21,\)"):
        env.step(torch.zeros(1, 21))  # a batch of one is not an action
    with pytest.raises(ValueError, match=r"\(21,\)"):
        env.step("left")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_action(bad):
    env = envs.make_env("cartpole_balance")
    env.reset()
    with pytest.raises(ValueError, match="non-finite"):
        env.step(torch.tensor([bad]))


def test_sequences_are_accepted_and_actions_clipped():
    a, b = envs.make_env("cartpole_swingup", seed=3), envs.make_env("cartpole_swingup", seed=3)
    a.reset(), b.reset()
    for _ in range(5):
        obs_a, r_a, _, _ = a.step([5.0])  # a list, out of range: clipped to 1
        obs_b, r_b, _, _ = b.step(torch.ones(1))
        assert torch.equal(obs_a, obs_b) and r_a == r_b
        # MuJoCo would clamp a limited actuator by itself; the wrapper clips before it gets there.
        assert a.dmc.physics.data.ctrl.tolist() == [1.0]


def test_quadruped_actions_map_onto_the_spec_bounds():
    env = envs.make_env("quadruped_walk", action_repeat=1)
    env.reset()
    spec = env.dmc.action_spec()
    env.step(torch.ones(12))
    assert env.dmc.physics.data.ctrl.tolist() == spec.maximum.tolist()  # lift reaches 1.1, extend 0.8
    env.step(-torch.ones(12))
    assert env.dmc.physics.data.ctrl.tolist() == spec.minimum.tolist()


def test_step_before_reset_and_after_done():
    env = envs.make_env("cartpole_balance")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(torch.zeros(1))
    env.reset()
    done = False
    while not done:
        _, _, done, _ = env.step(torch.zeros(1))
    with pytest.raises(RuntimeError, match=r"reset\(\)"):
        env.step(torch.zeros(1))
    env.reset()  # and then it works again
    env.step(torch.zeros(1))


# ---------------------------------------------------------------------------------------------
# Episodes, rewards, seeding
# ---------------------------------------------------------------------------------------------


def test_episode_is_500_steps_at_action_repeat_2():
    env = envs.make_env("cartpole_balance", action_repeat=2)
    env.reset()
    dones = [env.step(torch.zeros(1))[2] for _ in range(500)]
    assert dones == [False] * 499 + [True]  # 1000 control steps / 2
    env.reset()
    for _ in range(499):
        env.step(torch.zeros(1))
    _, _, done, info = env.step(torch.zeros(1))
    assert done and info == {"discount": 1.0, "physics_error": False}  # a time limit, not a terminal


def test_reward_is_summed_over_action_repeat():
    twice = envs.make_env("walker_walk", action_repeat=2, seed=5)
    once = envs.make_env("walker_walk", action_repeat=1, seed=5)
    assert torch.equal(twice.reset(), once.reset())
    for action in random_actions(10, 6):
        obs2, r2, _, _ = twice.step(action)
        _, r1a, _, _ = once.step(action)
        obs1, r1b, _, _ = once.step(action)
        assert torch.equal(obs2, obs1)
        assert r2 == pytest.approx(r1a + r1b, abs=1e-12)
        assert r2 != pytest.approx(r1b)  # a sum, not the last sub-step's reward


def test_same_seed_same_trajectory_different_seed_differs():
    a, b, c = (envs.make_env("humanoid_walk", seed=s) for s in (0, 0, 1))
    obs_a, obs_b, obs_c = a.reset(), b.reset(), c.reset()
    assert torch.equal(obs_a, obs_b) and not torch.equal(obs_a, obs_c)
    for action in random_actions(20, 21):
        obs_a, r_a, _, _ = a.step(action)
        obs_b, r_b, _, _ = b.step(action)
        assert torch.equal(obs_a, obs_b) and r_a == r_b


def test_reset_continues_the_random_stream():
    a, b = envs.make_env("humanoid_walk", seed=7), envs.make_env("humanoid_walk", seed=7)
    first_a, second_a = a.reset(), a.reset()
    first_b, second_b = b.reset(), b.reset()
    assert not torch.equal(first_a, second_a)  # a new episode starts elsewhere...
    assert torch.equal(first_a, first_b) and torch.equal(second_a, second_b)  # ...reproducibly


def test_true_terminal_has_discount_zero(monkeypatch):
    env = envs.make_env("cartpole_balance", action_repeat=2)
    env.reset()
    observation = env.dmc.task.get_observation(env.dmc.physics)
    monkeypatch.setattr(env.dmc, "step", lambda action: dm_env.termination(reward=0.5, observation=observation))
    _, reward, done, info = env.step(torch.zeros(1))
    assert done and reward == 0.5 and info["discount"] == 0.0  # stopped after the first sub-step


# ---------------------------------------------------------------------------------------------
# Physics errors end the episode, not the run
# ---------------------------------------------------------------------------------------------


def test_physics_error_mid_repeat_ends_episode(monkeypatch):
    env = envs.make_env("walker_walk", action_repeat=2, seed=1)
    twin = envs.make_env("walker_walk", action_repeat=1, seed=1)
    before = env.reset()
    twin.reset()
    action = random_actions(1, 6)[0]
    _, first_reward, _, _ = twin.step(action)

    real_step, calls = env.dmc.step, []
    def step_then_diverge(ctrl):
        calls.append(1)
        if len(calls) == 2:
            raise PhysicsError("simulated divergence")
        return real_step(ctrl)
    monkeypatch.setattr(env.dmc, "step", step_then_diverge)

    obs, reward, done, info = env.step(action)
    assert done and info["physics_error"] is True
    assert reward == first_reward  # the reward of the one sub-step that worked
    assert torch.equal(obs, before)  # the last good observation
    with pytest.raises(RuntimeError, match="reset"):
        env.step(action)


def test_real_physics_error_is_caught_and_reset_recovers():
    env = envs.make_env("cartpole_balance")
    env.reset()
    env.dmc.physics.data.qpos[:] = float("nan")  # MuJoCo flags this as a bad state -> PhysicsError
    obs, reward, done, info = env.step(torch.zeros(1))
    assert done and info["physics_error"] and reward == 0.0 and torch.isfinite(obs).all()
    obs = env.reset()
    obs, _, done, info = env.step(torch.zeros(1))
    assert torch.isfinite(obs).all() and not done and not info["physics_error"]


# ---------------------------------------------------------------------------------------------
# Control units
# ---------------------------------------------------------------------------------------------


def test_humanoid_joint_units():
    env = envs.make_env("humanoid_walk", units="joint")
    units = dict(zip(env.unit_names, env.control_units))
    assert units["right_hip"] == [3, 4, 5]
    assert units["abdomen"] == [0, 1, 2]
    assert units["right_shoulder"] == [15, 16] and units["right_ankle"] == [7, 8]
    assert units["right_knee"] == [6]
    assert len(env.control_units) == len(env.unit_names) == 11
    assert sorted(i for unit in env.control_units for i in unit) == list(range(21))  # each index once
    assert env.action_dim == 21  # the action space itself is unchanged


def test_joint_units_where_nothing_groups():
    for task, n in [("walker_walk", 6), ("point_mass_easy", 2), ("swimmer_swimmer6", 5)]:
        env = envs.make_env(task, units="joint")
        assert env.control_units == [[i] for i in range(n)], task
        assert env.unit_names == env.action_names, task


def test_group_control_units_rule():
    names = ["hip_x", "hip_y", "knee", "arm1", "arm2", "motor_0", "motor_1", "lonely_z"]
    units, unit_names = envs.group_control_units(names)
    assert units == [[0, 1], [2], [3, 4], [5], [6], [7]]
    assert unit_names == ["hip", "knee", "arm", "motor_0", "motor_1", "lonely_z"]
    # Tendon actuators (drives_joint False) never group.
    units, _ = envs.group_control_units(["t1", "t2"], drives_joint=[False, False])
    assert units == [[0], [1]]


# ---------------------------------------------------------------------------------------------
# MyoSuite (optional backend; .ci/run installs it, so in CI these tests run)
# ---------------------------------------------------------------------------------------------

needs_myosuite = pytest.mark.skipif(not envs.myosuite_available(),
                                    reason=f"myosuite is not installed ({envs.MYO_INSTALL})")
MYO_SHAPES = {"myo_key_turn_hard": 93, "myo_pen_twirl_hard": 83, "myo_pose_hard": 108}


def test_ci_installs_myosuite():
    """CI must run the MyoSuite tests, not skip them: .ci/run installs requirements-myosuite.txt."""
    if os.environ.get("CI"):
        assert envs.myosuite_available(), "CI without myosuite: the MyoSuite tests would be skipped"


def test_importing_envs_does_not_import_myosuite():
    code = "import sys, envs; envs.list_tasks(); print('myosuite' in sys.modules, 'gymnasium' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.split() == ["False", "False"]


def test_missing_myosuite_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(envs, "myosuite_available", lambda: False)
    with pytest.raises(ImportError, match="pip install -r requirements-myosuite.txt"):
        envs.make_env("myo_pose_hard")
    # bad arguments are still reported first, as ValueErrors, without touching myosuite
    with pytest.raises(ValueError, match="obs"):
        envs.make_env("myo_pose_hard", obs="rgb")


@needs_myosuite
@pytest.mark.parametrize("task", sorted(MYO_SHAPES))
def test_myo_tasks_make_reset_step(task):
    env = envs.make_env(task, action_repeat=1)
    assert (env.action_dim, env.obs_shape) == (39, (MYO_SHAPES[task],))
    # muscle names from the MuJoCo model (with an "_r" suffix in the pose model), one control unit each
    assert len(env.action_names) == len(set(env.action_names)) == 39
    assert any(name.startswith("FDP2") for name in env.action_names)  # index-finger deep flexor
    assert env.control_units == [[i] for i in range(39)] and env.unit_names == env.action_names
    obs = env.reset()
    assert isinstance(obs, torch.Tensor) and obs.dtype == torch.float32 and obs.shape == (MYO_SHAPES[task],)
    for action in random_actions(5, 39):
        obs, reward, done, info = env.step(action)
        # tensors only at the border: a tensor observation, Python numbers for everything else
        assert isinstance(obs, torch.Tensor) and obs.dtype == torch.float32 and obs.shape == (MYO_SHAPES[task],)
        assert type(reward) is float and type(done) is bool
        assert set(info) == {"discount", "physics_error", "success"}
        assert type(info["discount"]) is float and info["success"] in (0.0, 1.0)
        if done:
            break
    env.close()


@needs_myosuite
def test_myo_episode_ends_at_the_task_time_limit():
    """Pose: 100 MyoSuite steps; with action 0 (low excitation) nothing terminates early, so the time limit
    (a truncation: discount 1) ends the episode after 50 steps at action repeat 2."""
    env = envs.make_env("myo_pose_hard", action_repeat=2)
    env.reset()
    steps, done = 0, False
    while not done:
        _, _, done, info = env.step(torch.zeros(39))
        steps += 1
    assert steps == 50 and info["discount"] == 1.0
    with pytest.raises(RuntimeError, match="reset"):
        env.step(torch.zeros(39))
    env.close()


@needs_myosuite
def test_myo_terminal_has_discount_zero():
    """Pen twirl ends (terminated) when the pen falls; that is a true terminal, discount 0."""
    env = envs.make_env("myo_pen_twirl_hard", action_repeat=1)
    env.reset()
    done, steps = False, 0
    while not done:
        _, _, done, info = env.step(torch.ones(39))  # every muscle at full excitation
        steps += 1
    assert steps < 50 and info["discount"] == 0.0  # dropped before the 50-step limit
    env.close()


@needs_myosuite
def test_myo_same_seed_same_trajectory_different_seed_differs():
    def trajectory(seed):
        env = envs.make_env("myo_pose_hard", seed=seed)
        obs = [env.reset()] + [env.step(a)[0] for a in random_actions(4, 39)]
        obs.append(env.reset())  # the second episode continues the seeded stream
        env.close()
        return torch.stack(obs)
    a, b, c = trajectory(3), trajectory(3), trajectory(4)
    assert torch.equal(a, b)
    assert not torch.equal(a[0], c[0])     # the random target pose differs
    assert not torch.equal(a[0], a[-1])    # and so does the next episode's


@needs_myosuite
def test_myo_pixels_and_render():
    env = envs.make_env("myo_key_turn_hard", obs="pixels", size=32)
    obs = env.reset()
    assert obs.shape == (3, 32, 32) and obs.dtype == torch.uint8 and obs.float().std() > 5  # not blank
    obs, _, _, _ = env.step(torch.zeros(39))
    assert obs.shape == (3, 32, 32)
    frame = env.render(48)
    assert frame.shape == (48, 48, 3) and frame.dtype == torch.uint8
    env.close()


@needs_myosuite
def test_myo_bad_actions():
    env = envs.make_env("myo_pose_hard")
    env.reset()
    with pytest.raises(ValueError, match=r"\(39,\)"):
        env.step(torch.zeros(21))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(torch.full((39,), float("nan")))
    env.close()


@needs_myosuite
def test_myo_success_is_reported():
    """Put the pose hand exactly at its target pose: the task calls that solved, and so does info."""
    env = envs.make_env("myo_pose_hard", action_repeat=1)
    env.reset()
    _, _, _, info = env.step(torch.zeros(39))
    assert info["success"] == 0.0                   # the random target is far from the start pose
    task = env.gym_env.unwrapped
    task.data.qpos[:] = task.target_jnt_value       # (myosuite's own attribute: the target joint angles)
    task.data.qvel[:] = 0.0
    _, _, _, info = env.step(torch.zeros(39))
    assert info["success"] == 1.0
    env.close()


@needs_myosuite
def test_myo_unstable_simulation_is_a_truncation_not_a_terminal():
    """As for dm_control's PhysicsError: a blow-up ends the episode with discount 1 and the last
    good observation, not as a terminal state the continue head would learn."""
    env = envs.make_env("myo_key_turn_hard", action_repeat=1)
    env.reset()
    before, _, _, _ = env.step(torch.zeros(39))
    env.gym_env.unwrapped.data.qvel[:] = 1e12       # make the next MuJoCo step diverge
    obs, _, done, info = env.step(torch.zeros(39))
    assert done and info["physics_error"] and info["discount"] == 1.0
    assert torch.equal(obs, before)
    env.reset()                                     # and the env recovers
    _, _, _, info = env.step(torch.zeros(39))
    assert not info["physics_error"]
    env.close()


# ---------------------------------------------------------------------------------------------
# VecEnv: N envs stepped as one batch (the evaluation episodes run side by side)
# ---------------------------------------------------------------------------------------------

def test_vec_env_steps_each_env_as_it_would_step_alone():
    """Row i of a VecEnv's observations and rewards is env i stepped alone with row i of the actions."""
    seeds, g = [3, 4], torch.Generator().manual_seed(0)
    vec = envs.make_vec_env("walker_walk", seeds)
    alone = [envs.make_env("walker_walk", seed=s) for s in seeds]
    obs = vec.reset()
    assert obs.shape == (2, *alone[0].obs_shape) and vec.action_dim == alone[0].action_dim
    assert all(torch.equal(obs[i], e.reset()) for i, e in enumerate(alone))
    assert not torch.equal(obs[0], obs[1])                       # the seeds differ
    for _ in range(5):
        actions = torch.rand(2, vec.action_dim, generator=g) * 2 - 1
        obs, reward, done, infos = vec.step(actions)
        assert reward.dtype == torch.float64 and done.dtype == torch.bool
        for i, e in enumerate(alone):
            o, r, d, info = e.step(actions[i])
            assert torch.equal(obs[i], o) and reward[i].item() == r and bool(done[i]) == d and infos[i] == info


def test_vec_env_leaves_an_ended_episode_alone_until_reset():
    """An env whose episode has ended is not stepped again: its last observation, reward 0, done True;
    the others go on. reset() starts all of them again."""
    vec = envs.VecEnv([envs.make_env("cartpole_balance", max_frames=4), envs.make_env("cartpole_balance", max_frames=8)])
    vec.reset()
    for _ in range(2):
        obs, reward, done, _ = vec.step(torch.zeros(2, 1))
    assert done.tolist() == [True, False]
    last = obs[0].clone()
    obs, reward, done, infos = vec.step(torch.ones(2, 1))       # env 0 is over: not stepped (no error)
    assert torch.equal(obs[0], last) and reward[0].item() == 0.0 and infos[0] == {} and done.tolist() == [True, False]
    obs, reward, done, _ = vec.step(torch.ones(2, 1))
    assert done.tolist() == [True, True] and reward[1].item() > 0
    assert vec.reset().shape == (2, 5) and not vec.step(torch.zeros(2, 1))[2].any()


def test_vec_env_rejects_actions_of_the_wrong_shape():
    vec = envs.make_vec_env("cartpole_balance", [0, 1])
    vec.reset()
    with pytest.raises(ValueError, match=r"\(2, 1\)"):
        vec.step(torch.zeros(1))
    with pytest.raises(ValueError, match="at least one"):
        envs.VecEnv([])


def test_vec_env_autoreset_starts_the_next_episode_and_hands_over_the_last_observation():
    vec = envs.VecEnv([envs.make_env("cartpole_balance", max_frames=4), envs.make_env("cartpole_balance", max_frames=6)],
                      autoreset=True)
    twin = envs.make_env("cartpole_balance", max_frames=4)
    vec.reset(), twin.reset()
    for t in range(2):
        obs, _, done, infos = vec.step(torch.zeros(2, 1))
        last, _, _, _ = twin.step(torch.zeros(1))
    assert done.tolist() == [True, False]
    assert torch.equal(infos[0]["final_obs"], last) and "final_obs" not in infos[1]
    assert torch.equal(obs[0], twin.reset())                    # the next episode of env 0 has begun
    obs, reward, done, _ = vec.step(torch.zeros(2, 1))          # ... and is stepped
    assert done.tolist() == [False, True] and reward[0].item() > 0
