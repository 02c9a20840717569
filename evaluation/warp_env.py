"""A batch of episodes as MuJoCo Warp worlds: reset, step, freeze, all on one device in torch."""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence, TypeVar

import numpy as np
import torch

from evaluation.tasks.base import ResetSample, Sim, Task, TaskState, WarpSizes
from yoeo_policies.config import is_count

_T = TypeVar("_T")

NOSLIP_BLOCK_DIM = 1
"""Default threads per block of MuJoCo Warp's no-slip kernel (see :class:`WarpBatchEnv`)."""
_STATE_FIELDS = ("qpos", "qvel", "act", "qacc_warmstart", "time", "ctrl")
"""Data fields that carry a world from one step to the next (restored for frozen worlds)."""


def _import_warp():  # -> tuple[module, module]
    """``(warp, mujoco_warp)``, with Warp initialised quietly."""
    import warp as wp

    if wp.config.log_level == wp.LOG_INFO:
        wp.config.log_level = wp.LOG_WARNING  # no banner and no per-module load lines
    import mujoco_warp as mjw

    wp.init()
    return wp, mjw


def _overflow_bits() -> tuple[int, int]:
    """(capacity-overflow mask, solver-iteration mask) of ``mujoco_warp.OverflowType``."""
    _, mjw = _import_warp()

    ot = mjw.OverflowType
    iterations = int(ot.ITERATIONS | ot.LS_ITERATIONS)
    return int(ot.ALL) & ~iterations, iterations


def overflow_names(bits: int) -> list[str]:
    """Names of the ``mujoco_warp.OverflowType`` bits set in ``bits``."""
    _, mjw = _import_warp()
    return [flag.name for flag in mjw.OverflowType if flag.value and flag.value & bits
            and flag is not mjw.OverflowType.ALL and flag.name is not None]


def default_warp_device() -> str:
    """``"cuda:0"`` when Warp sees a CUDA device, else ``"cpu"``."""
    wp, _ = _import_warp()
    return "cuda:0" if wp.is_cuda_available() else "cpu"


@dataclass
class StepOutput:
    """One batched env step. Frozen (inactive) worlds report reward 0 and all flags False.

    Attributes:
        obs: ``(nworld, obs_dim)`` observations after the step (unchanged for frozen worlds and for
            worlds that went non-finite).
        reward: ``(nworld,)`` rewards in the simulator dtype (float32).
        terminated: ``(nworld,)`` Gymnasium ``terminated``.
        truncated: ``(nworld,)`` ``TimeLimit`` truncation (``t >= max_episode_steps``).
        success: ``(nworld,)`` the task's per-step success flag.
        nonfinite: ``(nworld,)`` the world's state, observation or reward went NaN/inf this step;
            its physics state was put back to the one before the step.
        overflow: ``(nworld,)`` int32 MuJoCo Warp overflow bitmask raised during this step.
        obs_dict: the env's ``Dict`` observation after the step (nested dicts of ``(nworld, ...)``
            tensors, ``obs`` as its flat part) when the env keeps them (``dict_observations``), else ``None``.
    """

    obs: torch.Tensor
    reward: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    success: torch.Tensor
    nonfinite: torch.Tensor
    overflow: torch.Tensor
    obs_dict: dict[str, Any] | None = None


class WarpBatchEnv:
    """``nworld`` copies of a task on MuJoCo Warp, stepped together.

    Each world has its own ``np.random.Generator`` for resets (seeded like Gymnasium's
    ``reset(seed=...)``), its own step counter and its own task state. ``step`` takes an ``active``
    mask: inactive worlds are frozen (their physics state, observation and task state stay as they
    were). The ``frame_skip`` physics substeps run as one captured Warp graph where the device
    supports capture (CUDA, and Warp's CPU device), otherwise as plain launches.

    Args:
        task: the task definition.
        nworld: number of worlds.
        device: Warp device (``"cuda:0"``, ``"cpu"``); ``None`` picks CUDA when available.
        graph: capture the physics in a graph (``None``: wherever capture works).
        deterministic: on CUDA, ask MuJoCo Warp for deterministic contact order, constraint rows and
            atomics (``DeterminismType.ALL``). Off by default: it made the physics 3.4x slower on an
            H200 (HalfCheetah 4.70 vs 1.37 ms, Hopper 16.9 vs 4.95 ms per env step at 100 worlds),
            and float32 run-to-run differences remain either way. The CPU device is deterministic.
        sizes: contact/constraint buffer sizes; defaults to ``task.warp_sizes``.
        max_episode_steps: truncation limit; defaults to the task's (Gymnasium's ``TimeLimit``).
        dict_observations: also keep the env's ``Dict`` observation of every world (:attr:`obs_dict`,
            ``StepOutput.obs_dict``; tasks with a ``Dict`` observation space only, e.g. kitchen).
        step_graph: on CUDA, capture the whole env step (action mapping, physics substeps, reward,
            termination, observation, freezing) in one torch CUDA graph from the second step on, so
            that a step costs one graph launch instead of about a hundred small kernel launches
            (``None``: on CUDA with a physics graph). A step that cannot be captured falls back to
            eager launches; :attr:`step_graph_error` says why. With a step graph the tensors of a
            :class:`StepOutput` are buffers that the next step overwrites: copy what you keep.
        fuse_ops: compile the torch work around the physics (action mapping, reward, termination,
            observation, non-finite checks, freezing) with ``torch.compile``, which fuses its ~100 small
            ops into a few kernels; the first step compiles (seconds per task and world count). Off by
            default until measured on a GPU (``bench/check_step_graph.py --fuse``); the results agree with
            the unfused step to float rounding, not bit for bit.
        noslip_block_dim: threads per block of MuJoCo Warp's no-slip kernel (``Model.block_dim.noslip_solve``,
            32 in MuJoCo Warp; ``None``: :data:`NOSLIP_BLOCK_DIM`, 1). The kernel runs one thread per world; in blocks of 1 each world gets a warp of its
            own, which took the Adroit physics along trained policies' episodes from 136 to 39 ms per env step
            at 400 worlds on an H100 (Relocate; ``bench/profile_physics.py``), the no-slip solve being 96% of it.
            The arithmetic per world is the same; the results differ only as two runs of the same launch do
            (MuJoCo Warp's float32 atomics). Only the tasks with a no-slip solve (the Adroit hands) are affected.
    """

    def __init__(
        self,
        task: Task,
        nworld: int,
        device: str | None = None,
        graph: bool | None = None,
        deterministic: bool = False,
        sizes: WarpSizes | None = None,
        max_episode_steps: int | None = None,
        dict_observations: bool = False,
        step_graph: bool | None = None,
        fuse_ops: bool = False,
        noslip_block_dim: int | None = None,
    ) -> None:
        if nworld < 1:
            raise ValueError(f"nworld must be >= 1, got {nworld}")
        noslip_block_dim = NOSLIP_BLOCK_DIM if noslip_block_dim is None else noslip_block_dim
        if not is_count(noslip_block_dim, 1):
            raise ValueError(f"noslip_block_dim must be an integer >= 1, got {noslip_block_dim!r}")
        if dict_observations and not task.has_dict_observation:
            raise ValueError(f"{task.label} has {type(task.env_observation_space).__name__} observations, "
                             "not a Dict: dict_observations needs a task like FrankaKitchen-v1")
        t_start = time.perf_counter()
        wp, mjw = _import_warp()
        self.task = task
        self.nworld = int(nworld)
        self.wp_device = wp.get_device(device or default_warp_device())
        self.device = torch.device(wp.device_to_torch(self.wp_device))
        self.frame_skip = task.frame_skip
        self.max_episode_steps = int(max_episode_steps or task.max_episode_steps)
        self._capacity_mask, _ = _overflow_bits()
        self.sizes = sizes = sizes or task.warp_sizes

        self._torch_stream: torch.cuda.Stream | None = None
        self._wp_stream = None
        if self.wp_device.is_cuda:
            self._torch_stream = torch.cuda.Stream(device=self.device)
            self._wp_stream = wp.stream_from_torch(self._torch_stream)

        self.mjm = task.warp_mj_model()
        self.physics_capture_error: str | None = None
        """Why the last capture of the physics substeps failed (``None``: it did, or none was tried)."""
        with self.stream_scope():
            batch_sizes = {name: self.nworld for name in task.batched_model_fields}
            self.m = mjw.put_model(self.mjm, batch_sizes=batch_sizes or None)
            self.m.opt.warn_overflow = 0  # overflows are reported per episode instead of printed
            self.m.block_dim.noslip_solve = noslip_block_dim
            if self.wp_device.is_cuda and deterministic:
                self.m.opt.deterministic = mjw.DeterminismType.ALL
            self.d = mjw.make_data(self.mjm, nworld=self.nworld, nconmax=sizes.nconmax, njmax=sizes.njmax)
            self.sim = Sim.from_warp(self.mjm, self.m, self.d)
            self._reset_mask_wp = wp.zeros(self.nworld, dtype=bool)
            self._reset_mask = wp.to_torch(self._reset_mask_wp)
            self._overflow = wp.to_torch(self.d.overflow)
            self._state_views = {name: self.sim.data(name) for name in _STATE_FIELDS}

            # The first launches compile (or load) every kernel; then the substeps are captured.
            mjw.reset_data(self.m, self.d)
            mjw.forward(self.m, self.d)
            self._substeps()
            self._graph = self._capture() if graph is not False else None
            if graph and self._graph is None:
                raise RuntimeError(f"graph capture is not available on {self.wp_device}")
            mjw.reset_data(self.m, self.d)

        self._rngs: list[np.random.Generator | None] = [None] * self.nworld
        self._extras: dict[str, torch.Tensor] = {}
        self.state: TaskState = {}
        self._has_reset = False
        self.t = torch.zeros(self.nworld, dtype=torch.int64, device=self.device)
        self.obs = torch.zeros(self.nworld, task.obs_dim, dtype=torch.float32, device=self.device)
        self.dict_observations = bool(dict_observations)
        self.obs_dict: dict[str, Any] | None = None
        """The env's ``Dict`` observation of every world (with ``dict_observations``; set by ``reset``)."""
        self._all_active = torch.ones(self.nworld, dtype=torch.bool, device=self.device)
        if step_graph and not self.can_record_steps:
            raise ValueError("step_graph=True needs a CUDA device and a captured physics graph")
        self._want_step_graph = self.can_record_steps and step_graph is not False
        self._step_graph: torch.cuda.CUDAGraph | None = None
        self._step_inputs: tuple[torch.Tensor, torch.Tensor] | None = None
        self._step_output: StepOutput | None = None
        self._stepped = False  # the step graph is captured from the second step on (the first warms up)
        self._recording = False  # inside _record: steps run their body with raw substep launches
        self.fuses_ops = bool(fuse_ops)
        self._pre_physics_fn = compiled_if(fuse_ops, self._pre_physics)
        self._post_physics_fn = compiled_if(fuse_ops, self._post_physics)
        self.step_graph_error: str | None = None
        """Why the env step could not be captured (``None``: captured, or not tried)."""
        self.init_seconds = time.perf_counter() - t_start

    # ---- device scope --------------------------------------------------------------------------

    @contextlib.contextmanager
    def stream_scope(self) -> Iterator[None]:
        """Run the block's torch and Warp work on this env's stream, ordered after and before the caller's.

        On CUDA the env has its own stream (graph capture cannot use the legacy default stream): on
        entry it waits for the caller's queued work (the policy's actions), and on exit the caller's
        stream waits for the env's, so tensors handed back are ready wherever the caller uses them.
        """
        import warp as wp

        with contextlib.ExitStack() as stack:
            stack.enter_context(wp.ScopedDevice(self.wp_device))
            if self._torch_stream is None:
                yield
                return
            caller = torch.cuda.current_stream(self.device)
            if caller == self._torch_stream:  # nested (a step inside capture_steps): already ordered
                yield
                return
            self._torch_stream.wait_stream(caller)
            stack.enter_context(torch.cuda.stream(self._torch_stream))
            stack.enter_context(wp.ScopedStream(self._wp_stream))
            try:
                yield
            finally:
                caller.wait_stream(self._torch_stream)

    def synchronize(self) -> None:
        """Wait for all queued work of this env (for timing)."""
        if self._torch_stream is not None:
            self._torch_stream.synchronize()

    @property
    def uses_graph(self) -> bool:
        """Whether the physics substeps replay a captured graph."""
        return self._graph is not None

    @property
    def can_record_steps(self) -> bool:
        """Whether env steps can be recorded in a torch CUDA graph: a CUDA device and captured physics."""
        return self.wp_device.is_cuda and self._graph is not None

    @property
    def uses_step_graph(self) -> bool:
        """Whether whole env steps replay a captured torch CUDA graph (known after the second step)."""
        return self._step_graph is not None

    def _substeps(self) -> None:
        import mujoco_warp as mjw

        for _ in range(self.frame_skip):
            mjw.step(self.m, self.d)

    def _capture(self):  # -> wp.Graph | None  (call inside stream_scope: temporaries go on the env stream)
        import warp as wp

        try:
            with wp.ScopedCapture(device=self.wp_device, stream=self._wp_stream) as capture:
                self._substeps()
        except Exception as error:  # noqa: BLE001 - capture is an optimisation; eager launches are exact too
            self.physics_capture_error = f"{type(error).__name__}: {error}"
            return None
        self.physics_capture_error = None
        return capture.graph

    def recapture_physics(self) -> None:
        """Record the physics substeps' CUDA graph again, after a change to a MuJoCo Warp model option that a
        captured graph bakes in (``m.opt.noslip_iterations``, ``m.block_dim``).

        Nothing is simulated (the state is left as it is).

        Raises:
            RuntimeError: the capture failed (:attr:`physics_capture_error` says why); the env then keeps no
                graph and launches the physics eagerly, which is exact but slower.
        """
        with self.stream_scope():
            self._graph = self._capture()
        if self._graph is None:
            raise RuntimeError(f"capturing the physics again failed ({self.physics_capture_error}); the env now "
                               "launches it eagerly")

    def _physics(self) -> None:
        import warp as wp

        if self._graph is not None:
            wp.capture_launch(self._graph, stream=self._wp_stream)
        else:
            self._substeps()

    # ---- reset --------------------------------------------------------------------------------

    def reset(
        self,
        seeds: int | Sequence[int | None] | None = None,
        mask: torch.Tensor | np.ndarray | None = None,
        samples: Sequence[ResetSample] | None = None,
    ) -> torch.Tensor:
        """Reset the worlds in ``mask`` (all by default) and return the observations of all worlds.

        ``seeds`` follows ``gymnasium.vector`` conventions: an int ``s`` seeds world ``i`` with
        ``s + i``; a list gives one seed (or ``None``) per world; a ``None`` seed keeps drawing from
        the world's existing generator (a fresh random one the first time). ``samples`` skips the
        draws and uses the given resets, one per world in the mask (for packing policies on the same
        episodes).
        """
        import mujoco_warp as mjw

        worlds = self._mask_to_worlds(mask)
        if samples is None:
            samples = [self.task.reset_model(self._generator(w, seeds)) for w in worlds]
        elif len(samples) != len(worlds):
            raise ValueError(f"got {len(samples)} reset samples for {len(worlds)} worlds")
        index = torch.as_tensor(worlds, dtype=torch.int64, device=self.device)

        def stacked(arrays: Sequence[np.ndarray], dtype: torch.dtype) -> torch.Tensor:
            return torch.from_numpy(np.stack(arrays)).to(device=self.device, dtype=dtype)

        with self.stream_scope():
            self._reset_mask.zero_()
            self._reset_mask[index] = True
            mjw.reset_data(self.m, self.d, reset=self._reset_mask_wp)
            for name in self.task.batched_model_fields:
                values = stacked([s.model_fields[name] for s in samples], torch.float32)
                self.sim.model(name)[index] = values
            self.sim.qpos[index] = stacked([s.qpos for s in samples], torch.float32)
            self.sim.qvel[index] = stacked([s.qvel for s in samples], torch.float32)
            mjw.forward(self.m, self.d)

            for name in samples[0].extras:
                values = stacked([s.extras[name] for s in samples], torch.float32 if
                                 np.issubdtype(samples[0].extras[name].dtype, np.floating) else None)
                if name not in self._extras:
                    self._extras[name] = torch.zeros((self.nworld, *values.shape[1:]), dtype=values.dtype,
                                                     device=self.device)
                self._extras[name][index] = values
            fresh = self.task.initial_state(self.sim, self._extras)
            reset = self._reset_mask
            self._has_reset = True
            if self.state:
                _update_state(self.state, reset, fresh)
            else:  # copies: later steps update the state in place, never a tensor the task handed out
                self.state = {key: value.clone() for key, value in fresh.items()}
            self.t[index] = 0
            obs = self.task.observation(self.sim, self.state, self.t).to(torch.float32)
            self.obs.copy_(torch.where(reset[:, None], obs, self.obs))
            observed = self.obs.clone()
            self._update_obs_dict(observed)
        return observed

    def _update_obs_dict(self, obs: torch.Tensor) -> None:
        """Rebuild :attr:`obs_dict` around the flat ``obs`` from the current (restored) simulator state."""
        if self.dict_observations:
            self.obs_dict = self.task.observation_dict(self.sim, self.state, self.t, obs)

    def _mask_to_worlds(self, mask: torch.Tensor | np.ndarray | None) -> list[int]:
        if mask is None:
            return list(range(self.nworld))
        mask = np.asarray(mask.cpu() if isinstance(mask, torch.Tensor) else mask, dtype=bool)
        if mask.shape != (self.nworld,):
            raise ValueError(f"reset mask must have shape ({self.nworld},), got {mask.shape}")
        worlds = np.flatnonzero(mask).tolist()
        if not worlds:
            raise ValueError("reset mask selects no world")
        return worlds

    def _generator(self, world: int, seeds: int | Sequence[int | None] | None) -> np.random.Generator:
        if isinstance(seeds, (int, np.integer)):
            seed: int | None = int(seeds) + world
        elif seeds is None:
            seed = None
        else:
            if len(seeds) != self.nworld:
                raise ValueError(f"need {self.nworld} seeds (one per world), got {len(seeds)}")
            seed = seeds[world]
        if seed is not None or self._rngs[world] is None:
            self._rngs[world] = np.random.default_rng(seed)
        return self._rngs[world]

    # ---- step ---------------------------------------------------------------------------------

    def step(self, action: torch.Tensor, active: torch.Tensor | None = None) -> StepOutput:
        """Advance the active worlds by one env step with ``action`` (``(nworld, act_dim)``,
        on this env's device); inactive worlds are left exactly as they are."""
        with self.stream_scope():
            action = action.to(device=self.device, dtype=torch.float32)
            active = self._all_active if active is None else active.to(device=self.device, dtype=torch.bool)
            if self._recording:  # inside capture_steps: the caller's graph takes the raw substep launches
                return self._step_body(action, active, self._substeps)
            if self._want_step_graph and self._step_graph is None and self._stepped:
                self._capture_step(action, active)
            if self._step_graph is not None:
                assert self._step_inputs is not None and self._step_output is not None
                self._step_inputs[0].copy_(action)
                self._step_inputs[1].copy_(active)
                self._step_graph.replay()
                self.obs_dict = self._step_output.obs_dict
                return self._step_output
            self._stepped = True
            return self._step_body(action, active, self._physics)

    def _capture_step(self, action: torch.Tensor, active: torch.Tensor) -> None:
        """Record :meth:`_step_body` (physics as raw substep launches) into a torch CUDA graph on the
        env stream; on failure the env keeps stepping eagerly and :attr:`step_graph_error` says why."""
        inputs = (action.clone(), active.clone())
        try:
            graph, output = self._record(lambda: self._step_body(*inputs, self._substeps))
        except Exception as exc:  # noqa: BLE001 - the eager step computes the same, only slower
            self._want_step_graph = False
            self.step_graph_error = f"{type(exc).__name__}: {exc}"
            return
        self._step_graph, self._step_inputs, self._step_output = graph, inputs, output

    def _record(self, fn: Callable[[], _T]) -> tuple[torch.cuda.CUDAGraph, _T]:
        """``fn()`` recorded into a torch CUDA graph on the env stream (call inside :meth:`stream_scope`). Warp is
        told the capture is external, so the physics launches that ``fn`` makes join the same graph."""
        import warp as wp

        graph = torch.cuda.CUDAGraph()
        self._recording = True
        try:
            with torch.cuda.graph(graph, stream=self._torch_stream, capture_error_mode="thread_local"):
                wp.capture_begin(device=self.wp_device, stream=self._wp_stream, external=True,
                                 capture_mode=wp.CaptureMode.THREAD_LOCAL)
                try:
                    output = fn()
                finally:
                    wp.capture_end(device=self.wp_device, stream=self._wp_stream)
        finally:
            self._recording = False
        return graph, output

    def capture_steps(self, fn: Callable[[], _T]) -> tuple[torch.cuda.CUDAGraph, _T]:
        """Record ``fn()``, which may call :meth:`step` (and anything else on the device, e.g. a policy),
        into one torch CUDA graph; replay it with :meth:`replay`.

        The steps that ``fn`` makes are recorded as raw physics launches (not this env's own step graph),
        so one replay runs the whole of ``fn`` with a single launch. ``fn`` must be a fixed sequence of
        device ops with no host reads; what it reads and writes must live in tensors that outlive the
        graph (the graph replays on the same memory). The env must have stepped eagerly at least once
        since construction (kernel loading), and everything else ``fn`` runs must have run once on this
        env's stream (inside :meth:`stream_scope`), so that nothing is set up lazily during the recording.

        Raises:
            ValueError: not on CUDA, or the physics is not captured in a graph.
            RuntimeError: (or any error of ``fn``) the capture failed; the env's state is unchanged.
        """
        if not self.can_record_steps:
            raise ValueError("capture_steps needs a CUDA device and a captured physics graph")
        with self.stream_scope():
            return self._record(fn)

    def replay(self, graph: torch.cuda.CUDAGraph) -> None:
        """Replay a graph recorded by :meth:`capture_steps`, ordered after the caller's queued work."""
        with self.stream_scope():
            graph.replay()

    def _step_body(self, action: torch.Tensor, active: torch.Tensor, physics: Callable[[], None]) -> StepOutput:
        """One env step as a fixed sequence of device ops (no host reads), updating the env in place."""
        saved, before = self._pre_physics_fn(action)
        physics()
        observed, reward, terminated, truncated, success, nonfinite, overflow = self._post_physics_fn(
            action, active, saved, before)
        # Frozen and non-finite worlds were restored, so their Dict entries stay as they were.
        self._update_obs_dict(observed)
        return StepOutput(obs=observed, reward=reward, terminated=terminated, truncated=truncated, success=success,
                          nonfinite=nonfinite, overflow=overflow, obs_dict=self.obs_dict)

    def compile_fused_ops(self) -> StepOutput:
        """With ``fuse_ops``, compile the fused torch work of a step now rather than in the first step: one step in
        which every world is inactive and the physics is skipped, which changes nothing (inactive worlds are put
        back as they were; the kitchen's noise stream is indexed by the step counter, which stays). Call it after
        :meth:`reset` (the step reads the reset state); returns that step's output, all of it zero or unchanged."""
        if not self._has_reset:
            raise RuntimeError("call reset() before compile_fused_ops()")
        with self.stream_scope():
            inactive = torch.zeros(self.nworld, dtype=torch.bool, device=self.device)
            action = torch.zeros(self.nworld, self.task.act_dim, dtype=torch.float32, device=self.device)
            return self._step_body(action, inactive, lambda: None)

    def _pre_physics(self, action: torch.Tensor) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Save the state the step may have to restore, map the action to ``ctrl``, note what the reward needs."""
        task, sim = self.task, self.sim
        saved = {name: view.clone() for name, view in self._state_views.items()}
        sim.ctrl.copy_(task.action_to_ctrl(action, sim, self.state, self.t))
        before = task.before_step(sim, self.state)
        self._overflow.zero_()
        return saved, before

    def _post_physics(self, action: torch.Tensor, active: torch.Tensor, saved: dict[str, torch.Tensor],
                      before: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """Reward, termination and observation; frozen and non-finite worlds put back; the env updated in place.

        Returns ``(observation copy, reward, terminated, truncated, success, nonfinite, overflow)``.
        """
        task, sim = self.task, self.sim
        t_next = self.t + active.to(torch.int64)
        tr = task.transition(sim, action, before, self.state, t_next)
        obs = task.observation(sim, tr.state, t_next).to(torch.float32)
        reward = tr.reward.to(torch.float32)
        nonfinite = (
            ~torch.isfinite(sim.qpos).all(dim=1)
            | ~torch.isfinite(sim.qvel).all(dim=1)
            | ~torch.isfinite(obs).all(dim=1)
            | ~torch.isfinite(reward)
        ) & active
        restore = ~active | nonfinite
        for name, view in self._state_views.items():
            view.copy_(_where(restore, saved[name], view))
        _update_state(self.state, active, tr.state)
        self.obs.copy_(torch.where((active & ~nonfinite)[:, None], obs, self.obs))
        self.t.copy_(t_next)
        # A copy, so that observations handed out are not changed by later steps (eager steps).
        return (self.obs.clone(), torch.where(active, reward, torch.zeros_like(reward)), tr.terminated & active,
                (t_next >= self.max_episode_steps) & active, tr.success & active, nonfinite,
                torch.where(active, self._overflow, torch.zeros_like(self._overflow)))

    def capacity_overflow(self, bits: torch.Tensor) -> torch.Tensor:
        """True where ``bits`` has a buffer-capacity overflow (constraints or contacts dropped);
        solver iteration limits are not counted (MuJoCo C hits them silently too)."""
        return (bits & self._capacity_mask) != 0


def compiled_if(enabled: bool, fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` compiled with ``torch.compile`` (fixed shapes) when ``enabled``, else ``fn`` itself."""
    return torch.compile(fn, dynamic=False) if enabled else fn


def _where(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-world select: ``mask`` (nworld,) broadcast over the trailing dims of ``a``/``b``."""
    return torch.where(mask.view(-1, *([1] * (a.dim() - 1))), a, b)


def _update_state(state: TaskState, mask: torch.Tensor, new: TaskState) -> None:
    """``state[key] <- new[key]`` where ``mask``, in place (a captured step reads the same tensors)."""
    for key, value in new.items():
        if key in state:
            if value is not state[key]:
                state[key].copy_(_where(mask, value, state[key]))
        else:
            state[key] = value.clone()
