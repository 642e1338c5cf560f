"""DeepMind Control Suite tasks behind a tiny tensor API.

What this file is for: the FOCUS paper evaluates on DeepMind Control (DMC)
tasks such as humanoid walk and dog trot (Section 4). Everything else in this codebase speaks torch
tensors, while dm_control speaks NumPy arrays and `dm_env.TimeStep`s. This file is the border between
the two: arrays come in from dm_control and leave as tensors (`torch.as_tensor`), actions come in
as tensors and leave as arrays. Nothing here imports NumPy; the conversions use tensor/array methods.

It also defines the *control units* of the paper (Section 3.2, footnote 1): "each control unit
corresponds to a subset of action dimensions for a specific functional component (e.g. a joint in a
humanoid robot)". The preference policy samples one Bernoulli per control unit.

Borrowed from DreamerV3's DMC wrapper: action repeat with summed rewards, camera 2 for the quadruped
domain, actions in [-1, 1] rescaled to the action spec, and `discount` from dm_env passed on so that
the continue head can tell a true terminal (0.0) from a time limit (1.0).

MyoSuite (optional, the paper's Fig. 3): the three hard hand tasks `myo_key_turn_hard`,
`myo_pen_twirl_hard` and `myo_pose_hard` (39 muscles each) sit behind the same API in `MyoEnv` at the
end of this file. myosuite is imported only when one of them is made
(`pip install -r requirements-myosuite.txt`).

Usage:
    env = make_env("humanoid_walk")                      # state observations, action repeat 2
    obs = env.reset()                                    # float32 tensor (67,)
    obs, reward, done, info = env.step(torch.zeros(env.action_dim))
"""

import difflib
import importlib.util
import logging
import math
import os
import re
import warnings

# Headless rendering. Must be set before dm_control (and with it MuJoCo's GL backend) is imported.
# `setdefault` leaves a user's choice (e.g. MUJOCO_GL=osmesa) alone.
os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402  (imported after MUJOCO_GL on purpose)
import torch  # noqa: E402
from dm_control import suite  # noqa: E402
from dm_control.mujoco.wrapper.mjbindings import enums  # noqa: E402
from dm_control.rl.control import PhysicsError  # noqa: E402


# ---------------------------------------------------------------------------------------------
# Task names
# ---------------------------------------------------------------------------------------------

# dm_control names a task by a (domain, task) pair, e.g. ("ball_in_cup", "catch"). We name it by one
# string "domain_task". Both halves may contain '_' ("ball_in_cup", "swingup_sparse"), so a name is
# never split on '_': we look it up in this table built from the known pairs instead.
_TASKS = {f"{domain}_{task}": (domain, task) for domain, task in suite.ALL_TASKS}
assert len(_TASKS) == len(suite.ALL_TASKS), "two (domain, task) pairs share one name"

# MyoSuite's hard hand tasks of the paper (Fig. 3, Appendix B: 39 action dimensions each), by our
# name -> gymnasium id. "Hard" = the Random variants: the goal (key angle, pen orientation, hand pose)
# is drawn anew every episode.
MYO_TASKS = {
    "myo_key_turn_hard": "myoHandKeyTurnRandom-v0",
    "myo_pen_twirl_hard": "myoHandPenTwirlRandom-v0",
    "myo_pose_hard": "myoHandPoseRandom-v0",
}
MYO_INSTALL = "pip install -r requirements-myosuite.txt"

# Camera used for pixel observations and render(). Camera 0 of most domains is a tracking camera that
# shows the whole body; the quadruped's camera 0 is far away, so DreamerV3 uses camera 2 there.
_CAMERA = {"quadruped": 2}

# NOTE (not in the paper): images (pixel observations and videos) are rendered without shadows, reflections,
# skybox and multisampling: the body and the floor look as in dm_control's default images, the sky is black and the
# floor mirrors nothing. With software (EGL) rendering on a CPU that is 7-8x faster (64x64 on one core: walker
# 26.6 -> 3.7 ms a frame, humanoid 59.2 -> 7.1 ms), which is what makes training from pixels on two cores possible
# (`python bench.py render`, results/render.md). Pixel observations are then smoothed by supersampling
# (`supersampled` below); videos are not.
RENDER_FLAGS = {"shadow": False, "reflection": False, "skybox": False}
RENDER_OFFSAMPLES = 0   # multisamples of the offscreen buffer (the models ask for 4)


def supersampled(render, size):
    """A pixel observation: uint8 [3, size, size], the mean of each 2 x 2 block of render(2 * size) [2S, 2S, 3].

    NOTE (not in the paper): without multisampling, parts thinner than a pixel (ball_in_cup's cup walls and
    string, cartpole's rail) fall between the pixel centres and vanish at 32 x 32 (--size 32, the size the pixel
    runs of results/pixels.md train at): the cup of ball_in_cup_catch breaks into a few dots. Four samples per
    pixel keep them, and at these sizes the software renderer costs per frame, not per pixel, so twice the side
    costs about the same (results/render.md, with the images). Up to --size 128 the 2x image fits MuJoCo's
    offscreen buffer (640 x 480), so it is a true render, not an upscale."""
    image = render(2 * size).to(torch.float32).view(size, 2, size, 2, 3).mean((1, 3))
    return image.round().to(torch.uint8).permute(2, 0, 1).contiguous()


def scene_renderer(model, side, flags=RENDER_FLAGS, offsamples=RENDER_OFFSAMPLES):
    """A mujoco.Renderer of side x side images with the scene settings above (for MyoSuite's models, which
    dm_control's physics.render does not draw): the same images as physics.render(..., RENDER_FLAGS).
    bench.py render passes other flags and multisampling to time them."""
    import mujoco  # installed with dm_control
    model.vis.quality.offsamples = offsamples   # before the renderer makes its offscreen buffer
    renderer = mujoco.Renderer(model, side, side)
    for flag, on in flags.items():              # kept by the scene across update_scene calls
        renderer.scene.flags[getattr(mujoco.mjtRndFlag, f"mjRND_{flag.upper()}")] = on
    return renderer


def list_tasks():
    """All task names, sorted: every DMC suite task as 'domain_task' (e.g. 'humanoid_walk') and the
    MyoSuite tasks of MYO_TASKS (listed whether or not myosuite is installed)."""
    return sorted([*_TASKS, *MYO_TASKS])


def myosuite_available():
    """True when myosuite can be imported (checked without importing it)."""
    return importlib.util.find_spec("myosuite") is not None


# ---------------------------------------------------------------------------------------------
# Control units (Section 3.2, footnote 1)
# ---------------------------------------------------------------------------------------------

# An actuator name that ends in an axis suffix ("right_hip_x") or in digits right after a letter
# ("right_shoulder1") drives one axis of a multi-axis joint; the stem ("right_hip") names the joint.
# The stem must end in a letter, so "motor_0" (swimmer: the index of a *different* link) is left alone.
_AXIS_SUFFIX = re.compile(r"^(.*[A-Za-z])(_[xyz]|[0-9]+)$")


def group_control_units(action_names, drives_joint=None):
    """Group action dimensions into control units, one unit per joint.

    action_names: actuator names in action order.
    drives_joint: optional list of bools, True where the actuator drives a joint (not a tendon).
    Returns (units, unit_names): units is a list of lists of action indices, in order of first
    appearance; every index appears exactly once. A stem shared by a single actuator keeps the
    actuator's own name, so domains where nothing groups keep one unit per actuator.

    Example (humanoid): 'right_hip_x', 'right_hip_z', 'right_hip_y' at indices 3, 4, 5 become the unit
    'right_hip' = [3, 4, 5]; 'right_shoulder1', 'right_shoulder2' become 'right_shoulder'.
    """
    # NOTE (not in the paper): the paper's humanoid experiments use one unit per action dimension and
    # only say a unit *may* span several; this name rule is our reading of "a joint in a humanoid".
    stems = []
    for i, name in enumerate(action_names):
        match = _AXIS_SUFFIX.match(name)
        # NOTE (not in the paper): tendon actuators (point_mass 't1', 't2') are never grouped: their
        # digits count tendons, not axes of one joint.
        if match is None or (drives_joint is not None and not drives_joint[i]):
            stems.append(name)
        else:
            stems.append(match.group(1))
    order = list(dict.fromkeys(stems))  # unique stems, first-appearance order
    units = [[i for i, s in enumerate(stems) if s == stem] for stem in order]
    unit_names = [stem if len(unit) > 1 else action_names[unit[0]] for stem, unit in zip(order, units)]
    return units, unit_names


# ---------------------------------------------------------------------------------------------
# Construction: validate every argument first, so that nothing is half-created
# ---------------------------------------------------------------------------------------------


def make_env(task, obs="state", action_repeat=2, size=64, seed=0, units="action", max_frames=0):
    """Create a DMC task as an `Env`.

    task:          'domain_task', e.g. 'humanoid_walk', 'ball_in_cup_catch', 'dog_trot', or a MyoSuite
                   task, e.g. 'myo_key_turn_hard' (see list_tasks(); MyoSuite needs myosuite installed).
    obs:           'state' (float32 vector, the suite's observation dict flattened) or
                   'pixels' (uint8 [3, size, size] image).
    action_repeat: simulator control steps per env.step; rewards are summed over them.
    size:          image side for 'pixels' and the default of render().
    seed:          seeds the task's random stream (initial states, targets).
    units:         'action' (one control unit per action dimension, the paper's default) or
                   'joint' (actuators of one joint form one unit; see group_control_units).
    max_frames:    if > 0, end (truncate) every episode after this many simulator control steps,
                   e.g. for short test runs; 0 keeps the task's own limit (1000 for DMC; 200, 50 and
                   100 for MyoSuite's key turn, pen twirl and pose).
    """
    if not isinstance(task, str) or (task not in _TASKS and task not in MYO_TASKS):
        close = difflib.get_close_matches(str(task), list_tasks(), n=5)
        hint = f" Did you mean one of {close}?" if close else ""
        raise ValueError(f"unknown task {task!r}.{hint} Call envs.list_tasks() for all valid names.")
    if obs not in ("state", "pixels"):
        raise ValueError(f"obs must be 'state' or 'pixels', got {obs!r}")
    if isinstance(action_repeat, bool) or not isinstance(action_repeat, int) or action_repeat < 1:
        raise ValueError(f"action_repeat must be an int >= 1, got {action_repeat!r}")
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ValueError(f"size must be an int >= 1, got {size!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an int, got {seed!r}")
    if units not in ("action", "joint"):
        raise ValueError(f"units must be 'action' or 'joint', got {units!r}")
    if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 0:
        raise ValueError(f"max_frames must be an int >= 0, got {max_frames!r}")
    if task in MYO_TASKS:
        return MyoEnv(task, obs, action_repeat, size, seed, units, max_frames)
    return Env(task, obs, action_repeat, size, seed, units, max_frames)


class Env:
    """One DMC task. Observations and actions are torch tensors (on the CPU).

    reset() -> obs
    step(action) -> (obs, reward, done, info)
        obs:    float32 [obs_dim] for 'state', uint8 [3, size, size] for 'pixels'
        reward: python float, summed over the action_repeat simulator steps
        done:   True at the end of the episode (time limit, true terminal, or PhysicsError)
        info:   {'discount': dm_env's discount (0.0 on a true terminal, 1.0 otherwise),
                 'physics_error': True when the simulation diverged and ended the episode}
    """

    def __init__(self, task, obs, action_repeat, size, seed, units, max_frames=0):
        # Use make_env(), which validates the arguments; this constructor trusts them.
        domain, task_name = _TASKS[task]
        self.task, self.domain = task, domain
        self.obs_kind, self.action_repeat, self.size, self.seed = obs, action_repeat, size, seed
        # The wrapped dm_control environment, for what this wrapper does not expose (physics, specs).
        self.dmc = suite.load(domain, task_name, task_kwargs={"random": seed})
        self.camera = _CAMERA.get(domain, 0)
        physics = self.dmc.physics
        physics.model.vis.quality.offsamples = RENDER_OFFSAMPLES   # before the first image (RENDER_FLAGS)

        # Observations: the suite hands out an OrderedDict of arrays; its key order (the order of
        # observation_spec()) fixes where each entry lands in the flat state vector.
        obs_spec = self.dmc.observation_spec()
        self.obs_keys = list(obs_spec.keys())
        if obs == "state":
            self.obs_shape = (sum(math.prod(spec.shape) for spec in obs_spec.values()),)
        else:
            self.obs_shape = (3, size, size)

        # Actions: the agent always acts in [-1, 1]; the spec's bounds (float64 tensors [A]) map it
        # onto what the simulator expects.
        spec = self.dmc.action_spec()
        self.action_dim = int(spec.shape[0])
        # (.tolist(): the spec's arrays are read-only, which torch.as_tensor would warn about.)
        self._low = torch.tensor(spec.minimum.tolist(), dtype=torch.float64).reshape(self.action_dim)
        self._high = torch.tensor(spec.maximum.tolist(), dtype=torch.float64).reshape(self.action_dim)
        # Skip the (then identity) map when the spec is [-1, 1], so such actions pass through bit-exact.
        self._rescale = bool(((self._low != -1.0) | (self._high != 1.0)).any())
        self.action_names = [physics.model.id2name(i, "actuator") for i in range(self.action_dim)]

        # Control units: lists of action indices that the preference policy switches on and off together.
        if units == "action":
            self.control_units = [[i] for i in range(self.action_dim)]
            self.unit_names = list(self.action_names)
        else:
            drives_joint = [int(t) == enums.mjtTrn.mjTRN_JOINT for t in physics.model.actuator_trntype]
            self.control_units, self.unit_names = group_control_units(self.action_names, drives_joint)

        self._obs = None  # last observation handed out; None until reset()
        self._done = True  # step() needs a reset() first
        self.max_frames, self._frames = max_frames, 0

    # -----------------------------------------------------------------------------------------
    # The episode loop
    # -----------------------------------------------------------------------------------------

    def reset(self):
        """Start a new episode and return its first observation.

        The task's random stream is not re-seeded: episode k of a seed is the same on every run,
        but episodes 1 and 2 of one env differ (as in dm_control).
        """
        timestep = self.dmc.reset()
        self._obs = self._observe(timestep)
        self._done, self._frames = False, 0
        return self._obs

    def step(self, action):
        """Apply `action` (tensor or sequence, shape [action_dim], values in [-1, 1]) for action_repeat steps."""
        if self._done:
            raise RuntimeError("the episode is over (or never started): call reset() before step()")
        ctrl = self._to_control(action)  # NumPy float64 array [A], handed straight to dm_control

        reward, discount, timestep = 0.0, 1.0, None
        for _ in range(self.action_repeat):
            try:
                timestep = self.dmc.step(ctrl)
            except PhysicsError:
                # The simulation diverged (NaN/huge state). End the episode, not the training run.
                # NOTE (not in the paper): the returned obs is the last one this Env handed out (after
                # a divergence the physics state cannot be observed or rendered), the reward is that of
                # the sub-steps that succeeded, and discount stays 1.0: a blow-up is a truncation,
                # not a terminal state of the task, so the continue head should not learn it as one.
                self._done = True
                return self._obs, reward, True, {"discount": discount, "physics_error": True}
            reward += float(timestep.reward)
            discount = float(timestep.discount)
            self._frames += 1
            if timestep.last():  # time limit (1000 control steps in DMC) or a true terminal
                self._done = True
                break
            if self.max_frames and self._frames >= self.max_frames:  # our own time limit: a truncation
                self._done = True
                break
        self._obs = self._observe(timestep)
        return self._obs, reward, self._done, {"discount": discount, "physics_error": False}

    def render(self, size=None):
        """RGB image of the current state from the observation camera: uint8 tensor [size, size, 3]."""
        physics = self.dmc.physics
        # dm_control returns a vertically flipped *view* (negative strides), which torch cannot wrap:
        # .copy() makes it a plain contiguous array first.
        return _square_image(lambda side: physics.render(height=side, width=side, camera_id=self.camera,
                                                         render_flag_overrides=RENDER_FLAGS).copy(),
                             physics.model.vis.global_, self.size if size is None else size)

    def close(self):
        """Free the simulator and its rendering context."""
        self.dmc.close()

    def __repr__(self):
        return (f"Env(task={self.task!r}, obs={self.obs_kind!r}, action_repeat={self.action_repeat}, "
                f"obs_shape={self.obs_shape}, action_dim={self.action_dim})")

    # -----------------------------------------------------------------------------------------
    # Plumbing: the tensor <-> array border
    # -----------------------------------------------------------------------------------------

    def _observe(self, timestep):
        """dm_env TimeStep -> observation tensor."""
        if self.obs_kind == "pixels":
            return supersampled(self.render, self.size)
        # Each entry is an array of shape () (e.g. head_height), (n,) or more; flatten and concatenate
        # in observation_spec() order. The cast to float32 copies, so nothing aliases dm_control memory.
        parts = [torch.as_tensor(timestep.observation[key], dtype=torch.float32).reshape(-1)
                 for key in self.obs_keys]
        return torch.cat(parts)  # (obs_dim,)

    def _to_control(self, action):
        """Validate an agent action in [-1, 1] and turn it into the simulator's control array."""
        a = _check_action(action, self.action_dim, self.task)  # float64 tensor (A,), clamped to [-1, 1]
        # NOTE (not in the paper): as DreamerV3 does, [-1, 1] is mapped linearly onto the spec's
        # [low, high]. For almost every task that is [-1, 1] itself (the identity); the quadruped's
        # lift/extend actuators ([-1, 1.1] and [-0.8, 0.8]) are the exception, and a tanh policy could
        # not reach their full range otherwise. (lqr's "unbounded" spec, +-1e10, would be mapped too:
        # no FOCUS experiment uses lqr.)
        if self._rescale:
            a = self._low + (a + 1.0) * 0.5 * (self._high - self._low)  # (A,)
        return a.numpy()


class VecEnv:
    """N environments of one task stepped as one batch of tensors, one after another in this process.

    reset() -> obs [N, ...]
    step(actions [N, A]) -> (obs [N, ...], reward float64 [N], done bool [N], infos: N dicts)

    An env whose episode has ended is not stepped again until the next reset(): it reports its last
    observation, reward 0 and done True, and its row of `actions` is ignored. So N evaluation
    episodes run side by side even where some end early (a true terminal, a PhysicsError).
    With autoreset=True (training, fasttd3.py) an env whose episode ends starts the next one at once:
    its row of obs is the new episode's first observation, and infos[i]["final_obs"] the last
    observation of the episode that ended.
    """

    def __init__(self, envs, autoreset=False):
        if not envs:
            raise ValueError("VecEnv needs at least one env")
        self.envs, self.autoreset = list(envs), autoreset
        first = self.envs[0]
        self.n, self.action_dim, self.obs_shape = len(self.envs), first.action_dim, first.obs_shape
        self.control_units, self.unit_names = first.control_units, first.unit_names
        self._obs, self._done = None, [True] * self.n

    def reset(self):
        self._obs = [env.reset() for env in self.envs]
        self._done = [False] * self.n
        return torch.stack(self._obs)

    def step(self, actions):
        if tuple(actions.shape) != (self.n, self.action_dim):
            raise ValueError(f"actions must have shape ({self.n}, {self.action_dim}), got {tuple(actions.shape)}")
        reward, infos = torch.zeros(self.n, dtype=torch.float64), [{} for _ in range(self.n)]
        for i, env in enumerate(self.envs):
            if not self._done[i]:
                self._obs[i], reward[i], self._done[i], infos[i] = env.step(actions[i])
        done = torch.tensor(self._done)
        if self.autoreset:
            for i in torch.nonzero(done).flatten().tolist():
                infos[i]["final_obs"], self._obs[i], self._done[i] = self._obs[i], self.envs[i].reset(), False
        return torch.stack(self._obs), reward, done, infos

    def close(self):
        for env in self.envs:
            env.close()


def make_vec_env(task, seeds, autoreset=False, **kwargs):
    """A VecEnv of len(seeds) copies of make_env(task, seed=s, **kwargs), one per seed."""
    return VecEnv([make_env(task, seed=s, **kwargs) for s in seeds], autoreset)


def _check_action(action, action_dim, task):
    """An agent action (tensor or sequence) -> float64 CPU tensor [action_dim] clamped to [-1, 1],
    or a ValueError that says what is wrong with it."""
    try:
        if isinstance(action, torch.Tensor):
            a = action.detach().to(device="cpu", dtype=torch.float64)
        else:
            a = torch.as_tensor(action, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"action must be a tensor or sequence of numbers of shape "
                         f"({action_dim},), got {type(action).__name__}: {err}") from None
    if tuple(a.shape) != (action_dim,):
        raise ValueError(f"action must have shape ({action_dim},) for {task}, got shape {tuple(a.shape)}")
    if not bool(torch.isfinite(a).all()):
        bad = torch.nonzero(~torch.isfinite(a)).flatten().tolist()
        raise ValueError(f"action has non-finite values (NaN or inf) at indices {bad}")
    return a.clamp(-1.0, 1.0)


def _check_size(size):
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ValueError(f"size must be an int >= 1, got {size!r}")


def _square_image(render_side, vis, size):
    """A size x size RGB image as a uint8 tensor [size, size, 3], from `render_side(side)`, which renders
    a side x side array; `vis` is the model's vis.global_ (it holds the offscreen buffer size).

    MuJoCo renders into an offscreen buffer of fixed size (640x480 unless the model says otherwise).
    NOTE (not in the paper): larger images are rendered at the largest square that fits and upscaled
    with OpenCV, so that render(512) for videos works on every domain.
    """
    _check_size(size)
    side = min(size, int(vis.offwidth), int(vis.offheight))
    image = render_side(side)  # array (side, side, 3)
    if side != size:
        image = cv2.resize(image, (size, size), interpolation=cv2.INTER_LINEAR)
    return torch.as_tensor(image, dtype=torch.uint8)  # (size, size, 3)


# ---------------------------------------------------------------------------------------------
# MyoSuite (optional): the paper's hard hand tasks behind the same API
# ---------------------------------------------------------------------------------------------

# Camera for pixels and render(), per task: the side views of the hand. On pen twirl the inner side
# view is mostly covered by the (large, yellow) target sphere, so that task uses the outer one.
_MYO_CAMERA = {"myo_key_turn_hard": "hand_side_inter", "myo_pen_twirl_hard": "hand_side_exter",
               "myo_pose_hard": "hand_side_inter"}


def _import_myosuite_gym():
    """myosuite's gymnasium module, imported on first use, or an ImportError that says how to get it."""
    if not myosuite_available():
        raise ImportError(f"the MyoSuite tasks ({', '.join(MYO_TASKS)}) need the myosuite package, "
                          f"which is not installed: {MYO_INSTALL}")
    try:
        from myosuite.utils import gym  # registers the myo* ids with gymnasium
    except ImportError as err:  # installed, but broken (e.g. a dependency missing)
        raise ImportError(f"myosuite is installed but cannot be imported ({err}); "
                          f"reinstall it with: {MYO_INSTALL}") from err
    return gym


class MyoEnv:
    """One MyoSuite task with the API of `Env` (same reset/step/render/close and attributes).

    A "frame" here is one step of the MyoSuite env, which itself runs `frame_skip` MuJoCo steps
    (10 for key turn and pose, 5 for pen twirl), as TD-MPC2 and the MyoSuite papers count them;
    `action_repeat` repeats on top of that. Actions: 39 muscle commands, the agent's [-1, 1] handed
    over as is; MyoSuite turns them into excitations with sigmoid(5 (a - 0.5)), about 0.0006 to 0.92.
    info also holds 'success': 1.0 when the task reports its goal as solved ("solved" in MyoSuite's
    info) at the last MyoSuite step of the agent's step, else 0.0. Key turn: key turned past 2 pi;
    pen twirl: pen orientation within cos > 0.95 of the target (a dropped pen ends the episode);
    pose: joint-angle distance to the target pose below 0.7 rad.

    NOTE (not in the paper): the paper used an older MyoSuite; myosuite 3.0's rewards and observations
    may differ from those, so returns here are not comparable with Fig. 3's numbers.
    """

    def __init__(self, task, obs, action_repeat, size, seed, units, max_frames=0):
        # Use make_env(), which validates the arguments; this constructor trusts them.
        gym = _import_myosuite_gym()
        self.task, self.domain = task, "myo"
        self.obs_kind, self.action_repeat, self.size, self.seed = obs, action_repeat, size, seed
        # myosuite 3.0's model builder makes MuJoCo warn "Attaching a spec with an empty prefix" on every
        # make (as a Python warning, and through absl's logger once dm_control is imported). It is about
        # saving the model, which we never do: both are silenced for the make, and only then.
        absl_logger = logging.getLogger("absl")
        level = absl_logger.level
        absl_logger.setLevel(logging.ERROR)
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
                self.gym_env = gym.make(MYO_TASKS[task])  # the wrapped gymnasium env (TimeLimit inside)
        finally:
            absl_logger.setLevel(level)
        self.model, self.data = self.gym_env.unwrapped.model, self.gym_env.unwrapped.data  # MjModel, MjData

        self.action_dim = int(self.gym_env.action_space.shape[0])  # 39
        if obs == "state":
            self.obs_shape = (int(math.prod(self.gym_env.observation_space.shape)),)  # 93, 83, 108
        else:
            self.obs_shape = (3, size, size)
        # The actuators are muscles (e.g. 'FDP2': flexor digitorum profundus of the index finger).
        self.action_names = [self.model.actuator(i).name for i in range(self.action_dim)]
        # Control units: one per muscle for both `units` settings. Muscles pull on tendons, not on one
        # joint each, so the joint grouping of group_control_units has nothing to group here.
        self.control_units = [[i] for i in range(self.action_dim)]
        self.unit_names = list(self.action_names)

        # Did the simulation blow up since the last reset? myosuite 3.0's own check (the one its
        # MjInstabilityTerminationWrapper calls), private, hence the fallback.
        self._unstable = getattr(self.gym_env.unwrapped, "_check_mj_instability_termination", lambda: False)
        self._renderers = {}  # side -> mujoco.Renderer, made on first use (each holds a GL context)
        self._obs, self._done = None, True
        self._seeded = False  # the first reset seeds the task's random stream, later ones continue it
        self.max_frames, self._frames = max_frames, 0

    def reset(self):
        """Start a new episode and return its first observation (seeded like Env: episode k of a
        seed is the same on every run)."""
        if self._seeded:
            observation, _ = self.gym_env.reset()
        else:
            observation, _ = self.gym_env.reset(seed=self.seed)
            self._seeded = True
        self._obs = self._observe(observation)
        self._done, self._frames = False, 0
        return self._obs

    def step(self, action):
        """Apply `action` (shape [39], values in [-1, 1]) for action_repeat MyoSuite steps."""
        if self._done:
            raise RuntimeError("the episode is over (or never started): call reset() before step()")
        ctrl = _check_action(action, self.action_dim, self.task).to(torch.float32).numpy()  # array (39,)
        reward, discount, success, observation = 0.0, 1.0, 0.0, None
        for _ in range(self.action_repeat):
            observation, r, terminated, truncated, info = self.gym_env.step(ctrl)
            reward += float(r)
            success = float(bool(info.get("solved", False)))
            self._frames += 1
            if terminated and self._unstable():
                # The simulation diverged: MuJoCo has already reset the state to the model's default
                # pose, and myosuite's wrapper reports it as terminated. We end the episode as Env does
                # on a dm_control PhysicsError instead: a truncation (discount 1, not a terminal the
                # continue head should learn), handing out the last good observation again.
                self._done = True
                return self._obs, reward, True, {"discount": 1.0, "physics_error": True, "success": 0.0}
            if terminated:  # the task's own end (e.g. the pen dropped): a true terminal
                discount, self._done = 0.0, True
                break
            if truncated or (self.max_frames and self._frames >= self.max_frames):  # a time limit
                self._done = True
                break
        obs = self._observe(observation)
        self._obs = obs
        return obs, reward, self._done, {"discount": discount, "physics_error": False, "success": success}

    def render(self, size=None):
        """RGB image of the current state from a side camera (_MYO_CAMERA): uint8 tensor [size, size, 3]."""
        def render_side(side):
            if side not in self._renderers:
                self._renderers[side] = scene_renderer(self.model, side)
            renderer = self._renderers[side]
            renderer.update_scene(self.data, camera=_MYO_CAMERA[self.task])
            return renderer.render()  # array (side, side, 3), a fresh copy
        return _square_image(render_side, self.model.vis.global_, self.size if size is None else size)

    def close(self):
        """Free the renderers and the simulator."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers = {}
        self.gym_env.close()

    def __repr__(self):
        return (f"MyoEnv(task={self.task!r}, obs={self.obs_kind!r}, action_repeat={self.action_repeat}, "
                f"obs_shape={self.obs_shape}, action_dim={self.action_dim})")

    def _observe(self, observation):
        """MyoSuite's flat observation array -> tensor (state), or a rendered image (pixels)."""
        if self.obs_kind == "pixels":
            return supersampled(self.render, self.size)
        return torch.tensor(observation.tolist(), dtype=torch.float32).reshape(-1)  # (obs_dim,), a copy
