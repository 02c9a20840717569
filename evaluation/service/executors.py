"""Where a batch of jobs runs: :class:`InProcessExecutor` (the worker's own thread) or :class:`RayExecutor` (one Ray
actor per GPU, or CPU actors where there are none). Both run :func:`run_batch`, which packs the batch's policies into
one ``evaluate_many`` call."""

from __future__ import annotations

import os
import socket
import threading
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from typing import Any, Callable, Mapping, Sequence

from evaluation.service.jobs import JobRecord
from evaluation.service.policies import load_job_policy

ProgressFn = Callable[[list[int]], bool]
"""Called with the episodes done per job of the batch (in order); returning False stops the batch."""

#: ``evaluate_many`` options an executor may set for every batch it runs.
EVALUATE_OPTIONS = ("num_envs", "vectorization", "graph", "step_graph", "fuse_ops", "rollout_graph")


class BatchStopped(Exception):
    """The progress callback asked to stop the batch (its jobs were cancelled or the worker is stopping)."""


@dataclass(frozen=True)
class BatchJob:
    """One job of a batch: which policy to load and the name its result carries."""

    job_id: str
    policy: str
    policy_kind: str
    name: str


@dataclass(frozen=True)
class Batch:
    """Jobs that share task, backend, seed, episodes and episode limit: one ``evaluate_many`` call."""

    batch_id: str
    jobs: tuple[BatchJob, ...]
    task: str
    episodes: int
    backend: str
    seed: int
    max_episode_steps: int | None = None

    @classmethod
    def from_records(cls, records: Sequence[JobRecord]) -> "Batch":
        """The batch of jobs claimed together (same batch id and batch key)."""
        if not records:
            raise ValueError("a batch needs at least one job")
        first = records[0].spec
        if any(r.spec.batch_key != first.batch_key or r.batch_id != records[0].batch_id for r in records):
            raise ValueError("jobs of one batch must share batch id, task, backend, seed, episodes and episode limit")
        counts: dict[str, int] = {}
        for r in records:
            counts[r.spec.policy] = counts.get(r.spec.policy, 0) + 1
        jobs = tuple(
            BatchJob(r.id, r.spec.policy, r.spec.policy_kind,
                     r.spec.policy if counts[r.spec.policy] == 1 else f"{r.spec.policy} [job {r.id[:8]}]")
            for r in records
        )
        return cls(batch_id=str(records[0].batch_id), jobs=jobs, task=first.task, episodes=first.episodes,
                   backend=first.backend, seed=first.seed, max_episode_steps=first.max_episode_steps)

    def to_dict(self) -> dict[str, Any]:
        """Plain fields (what is sent to a Ray actor)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Batch":
        """Inverse of :meth:`to_dict`."""
        fields = dict(data)
        fields["jobs"] = tuple(BatchJob(**job) for job in fields["jobs"])
        return cls(**fields)


@dataclass(frozen=True)
class JobOutcome:
    """What became of one job of a batch: an ``EvaluationResult`` JSON, or the error that stopped it."""

    job_id: str
    result: dict[str, Any] | None = None
    error: str | None = None
    ran_on: str = ""


def check_options(options: Mapping[str, Any] | None) -> dict[str, Any]:
    """The executor's ``evaluate_many`` options; unknown names are a ``ValueError``."""
    options = dict(options or {})
    unknown = sorted(set(options) - set(EVALUATE_OPTIONS))
    if unknown:
        raise ValueError(f"unknown evaluate option(s) {', '.join(unknown)}; allowed: {', '.join(EVALUATE_OPTIONS)}")
    return options


def run_batch(
    batch: Batch,
    on_progress: ProgressFn,
    options: Mapping[str, Any] | None = None,
    registry_dir: str | None = None,
    allow_hub: bool | None = None,
    ran_on: str = "",
) -> list[JobOutcome]:
    """Load each job's policy, then evaluate all that loaded in one ``evaluate_many`` call.

    A job whose policy does not load or does not fit the task fails alone; an error of the evaluation itself fails
    every job that was in it.

    Raises:
        BatchStopped: ``on_progress`` returned False.
    """
    from evaluation.api import evaluate_many, resolve_backend, warp_devices
    from evaluation.policy import PolicyAdapter
    from evaluation.tasks import get_task

    options = check_options(options)
    backend = resolve_backend(batch.backend)
    device = "cpu"
    warp_device = None
    if backend == "warp":
        warp_device, on = warp_devices()
        device = str(on)
    task = get_task(batch.task)
    outcomes: dict[str, JobOutcome] = {}
    policies: dict[str, Any] = {}
    loaded: list[BatchJob] = []
    for job in batch.jobs:
        try:
            policy = load_job_policy(job.policy, job.policy_kind, device=device, registry_dir=registry_dir,
                                     allow_hub=allow_hub)
            PolicyAdapter(policy, job.name).check_spaces(task)
        except Exception as exc:  # noqa: BLE001 - any load error belongs to that job only
            outcomes[job.job_id] = JobOutcome(job.job_id, error=_describe(exc), ran_on=ran_on)
            continue
        policies[job.name] = policy
        loaded.append(job)

    if loaded:
        positions = [batch.jobs.index(job) for job in loaded]

        def report(done: list[int]) -> None:
            per_job = [0] * len(batch.jobs)
            for position, count in zip(positions, done):
                per_job[position] = count
            if not on_progress(per_job):
                raise BatchStopped(batch.batch_id)

        try:
            results = evaluate_many(policies, task, episodes=batch.episodes, backend=backend, seed=batch.seed,
                                    device=warp_device, progress=False, max_episode_steps=batch.max_episode_steps,
                                    on_progress=report, **options)
        except BatchStopped:
            raise
        except Exception as exc:  # noqa: BLE001 - reported as the jobs' error, the worker goes on
            message = _describe(exc)
            for job in loaded:
                outcomes[job.job_id] = JobOutcome(job.job_id, error=message, ran_on=ran_on)
        else:
            for job, result in zip(loaded, results):
                outcomes[job.job_id] = JobOutcome(job.job_id, result=result.to_dict(), ran_on=ran_on)
    return [outcomes[job.job_id] for job in batch.jobs]


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


class Executor(ABC):
    """Runs batches. :meth:`run` blocks and is called from the worker's threads, at most :attr:`slots` at once."""

    name: str = "executor"

    @property
    @abstractmethod
    def slots(self) -> int:
        """How many batches may run at the same time."""

    @abstractmethod
    def run(self, batch: Batch, on_progress: ProgressFn) -> list[JobOutcome]:
        """Run one batch; one outcome per job, in order. Raises :class:`BatchStopped` when ``on_progress`` stops it."""

    def describe(self) -> dict[str, Any]:
        """What the executor runs on (for ``/health`` and logs)."""
        return {"name": self.name, "slots": self.slots}

    def close(self) -> None:
        """Release the executor's resources."""


class InProcessExecutor(Executor):
    """Runs each batch in the calling (worker) thread, one at a time.

    Args:
        options: ``evaluate_many`` options for every batch (see :data:`EVALUATE_OPTIONS`).
        registry_dir / allow_hub: passed to ``load_policy``.
    """

    name = "inprocess"

    def __init__(self, options: Mapping[str, Any] | None = None, registry_dir: str | None = None,
                 allow_hub: bool | None = None) -> None:
        self.options = check_options(options)
        self.registry_dir = registry_dir
        self.allow_hub = allow_hub
        self._where = f"{socket.gethostname()} pid {os.getpid()}"

    @property
    def slots(self) -> int:
        return 1

    def run(self, batch: Batch, on_progress: ProgressFn) -> list[JobOutcome]:
        return run_batch(batch, on_progress, self.options, self.registry_dir, self.allow_hub, ran_on=self._where)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError(
            "the Ray executor needs Ray, which is not installed: pip install 'yoeo-policies[ray]'"
        ) from exc
    return ray


class EvalActor:
    """The Ray actor body: runs batches in its own process, so the Warp kernels it compiled stay loaded.

    ``run`` executes in one actor thread while ``progress`` and ``cancel`` answer from another.
    """

    def __init__(self, index: int, options: Mapping[str, Any] | None, registry_dir: str | None,
                 allow_hub: bool | None) -> None:
        self.index = index
        self.options = check_options(options)
        self.registry_dir = registry_dir
        self.allow_hub = allow_hub
        self._progress: dict[str, list[int]] = {}
        self._cancelled: set[str] = set()
        self.batches = 0
        self.tasks: list[str] = []

    def info(self) -> dict[str, Any]:
        """Actor index, host, pid, GPUs and the tasks it has run."""
        import ray

        gpus = ray.get_gpu_ids()
        return {"actor": self.index, "host": socket.gethostname(), "pid": os.getpid(),
                "gpus": [str(g) for g in gpus], "batches": self.batches, "tasks": list(self.tasks)}

    def where(self) -> str:
        """Short description for job records."""
        info = self.info()
        gpus = f" gpu {','.join(info['gpus'])}" if info["gpus"] else ""
        return f"ray actor {self.index} ({info['host']} pid {info['pid']}{gpus})"

    def run(self, batch_fields: dict[str, Any]) -> list[dict[str, Any]]:
        """Run a batch; outcomes as plain dicts. A stopped batch returns ``[]``."""
        batch = Batch.from_dict(batch_fields)
        self._progress[batch.batch_id] = [0] * len(batch.jobs)

        def report(done: list[int]) -> bool:
            self._progress[batch.batch_id] = list(done)
            return batch.batch_id not in self._cancelled

        try:
            outcomes = run_batch(batch, report, self.options, self.registry_dir, self.allow_hub,
                                 ran_on=self.where())
        except BatchStopped:
            return []
        finally:
            self._progress.pop(batch.batch_id, None)
            self._cancelled.discard(batch.batch_id)
        self.batches += 1
        if batch.task not in self.tasks:
            self.tasks.append(batch.task)
        return [asdict(o) for o in outcomes]

    def progress(self, batch_id: str) -> list[int] | None:
        """Episodes done per job of a running batch (``None`` when it is not running here)."""
        return self._progress.get(batch_id)

    def cancel(self, batch_id: str) -> None:
        """Ask the running batch to stop at its next progress report."""
        self._cancelled.add(batch_id)


class RayExecutor(Executor):
    """One long-lived Ray actor per GPU (``num_gpus=1`` each), or ``num_actors`` CPU actors where the cluster has no
    GPU; a batch goes to an idle actor that last ran the same task when there is one, so its compiled Warp
    kernels are reused.

    Args:
        address: an existing cluster (``"auto"``, ``"ray://host:10001"``, ...); ``None`` starts a local Ray unless
            this process already called ``ray.init``.
        num_actors: actors to start (default: one per GPU, else one per CPU of the cluster).
        options: ``evaluate_many`` options for every batch (see :data:`EVALUATE_OPTIONS`).
        registry_dir / allow_hub: passed to ``load_policy`` inside the actors.
        poll_interval: seconds between progress polls of a running batch.
        init_kwargs: extra ``ray.init`` arguments when this executor starts Ray.
    """

    name = "ray"

    def __init__(self, address: str | None = None, num_actors: int | None = None,
                 options: Mapping[str, Any] | None = None, registry_dir: str | None = None,
                 allow_hub: bool | None = None, poll_interval: float = 0.25,
                 init_kwargs: Mapping[str, Any] | None = None) -> None:
        ray = self._ray = _import_ray()
        options = check_options(options)
        self.poll_interval = poll_interval
        self._started_ray = False
        if not ray.is_initialized():
            ray.init(address=address, **dict(init_kwargs or {}))
            self._started_ray = True
        resources = ray.cluster_resources()
        gpus = int(resources.get("GPU", 0))
        if num_actors is not None and not 1 <= num_actors <= (gpus or num_actors):
            raise ValueError(f"num_actors must be >= 1 (and at most the cluster's {gpus} GPUs, one actor each), "
                             f"got {num_actors}")
        count = num_actors or gpus or max(1, int(resources.get("CPU", 1)))
        actor_cls = ray.remote(EvalActor)
        per_actor = {"num_gpus": 1, "num_cpus": 1} if gpus else {"num_cpus": 1}
        self._actors = [
            actor_cls.options(max_concurrency=2, max_restarts=3, **per_actor).remote(i, options, registry_dir,
                                                                                     allow_hub)
            for i in range(count)
        ]
        self._where = ray.get([a.where.remote() for a in self._actors])
        self.uses_gpus = bool(gpus)
        self._idle = list(range(count))
        self._last_task: dict[int, str] = {}
        self._cond = threading.Condition()

    @property
    def slots(self) -> int:
        return len(self._actors)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "slots": self.slots, "gpus": self.uses_gpus, "actors": list(self._where)}

    def actor_info(self) -> list[dict[str, Any]]:
        """Each actor's host, pid, GPUs, batches run and tasks seen."""
        return self._ray.get([a.info.remote() for a in self._actors])

    def _acquire(self, task: str) -> int:
        with self._cond:
            while not self._idle:
                self._cond.wait()
            warm = [i for i in self._idle if self._last_task.get(i) == task]
            index = warm[0] if warm else next((i for i in self._idle if i not in self._last_task), self._idle[0])
            self._idle.remove(index)
            return index

    def _release(self, index: int, task: str) -> None:
        with self._cond:
            self._last_task[index] = task
            self._idle.append(index)
            self._cond.notify()

    def run(self, batch: Batch, on_progress: ProgressFn) -> list[JobOutcome]:
        ray = self._ray
        index = self._acquire(batch.task)
        actor = self._actors[index]
        try:
            pending = actor.run.remote(batch.to_dict())
            stopped = False
            while True:
                ready, _ = ray.wait([pending], timeout=self.poll_interval)
                if ready:
                    break
                done = ray.get(actor.progress.remote(batch.batch_id))
                if done is not None and not stopped and not on_progress(done):
                    actor.cancel.remote(batch.batch_id)
                    stopped = True
            outcomes = ray.get(pending)
        finally:
            self._release(index, batch.task)
        if not outcomes:
            raise BatchStopped(batch.batch_id)
        return [JobOutcome(**o) for o in outcomes]

    def close(self) -> None:
        for actor in self._actors:
            self._ray.kill(actor)
        self._actors = []
        if self._started_ray:
            self._ray.shutdown()

