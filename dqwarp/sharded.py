"""The low-level task sharded over worker processes: one :class:`LocomotionTask` per CPU core.

A Warp CPU kernel runs on one core and mujoco_warp cannot be stepped from two threads of one process
(``reference/NEWTON_CPU.md`` section 1), so on a CPU the only way to use several cores for physics is several
processes. :class:`ShardedTask` is an rsl-rl ``VecEnv`` with the attributes of
:class:`~dqwarp.tasks.locomotion.LocomotionTask` that splits its ``num_envs`` worlds into P contiguous slices and
gives each slice to a worker process. Worker ``k`` owns a ``LocomotionTask`` with ``world_offset`` = the global
index of its first world, so every per-world random stream (resets, commands, terrain, domain randomisation,
pushes) is the one a single task holding all worlds draws: for the same seed and actions, every world evolves
exactly as in one process.

Data path (allocated once, no pickling per step). The parent allocates every exchanged tensor in shared memory
with the global batch ``num_envs`` (actions, the three observation groups, rewards, dones, time-outs, episode
lengths, per-term rewards, commands, EE goals) and hands them to the workers when it starts them. Worker ``k``
reads its actions from, and writes its results to, the rows ``[offset_k, offset_k + n_k)``. Each step the parent
writes the actions, sends one byte down each worker's pipe, and waits for one byte back from every worker
(``multiprocessing.connection.wait`` on the pipes and the process sentinels together, so a dead worker is seen at
once). The parent does no physics: it only computes the per-term reward means for the log.

Failure and shutdown. A worker that raises sends its traceback up its pipe and exits; a worker that dies (a
signal, a segfault) is seen through its sentinel. Either way :meth:`ShardedTask.step` shuts down the other
workers and raises :class:`WorkerError` naming the worker, its worlds, its exit code and, if any, its traceback;
a worker that does not answer within ``step_timeout_s`` is reported the same way. :meth:`ShardedTask.close` (also
run by the context manager, at garbage collection and at interpreter exit) asks every worker to quit, then
terminates and finally kills those that do not, and reaps them all. Workers ignore SIGINT, so Ctrl-C reaches the
parent only, and exit on their own when the parent dies (their pipe reaches end-of-file).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import sys
import time
import traceback
import weakref

from dqwarp.tasks.locomotion import LocomotionConfig, reward_weights, step_log
from dqwarp.tasks.obs_buffers import ObsSnapshots

__all__ = ["ShardedTask", "WorkerError", "resolve_workers", "shard_sizes"]

_STEP, _QUIT, _READY, _DONE, _ERROR = b"s", b"q", b"r", b"k", b"e"


class WorkerError(RuntimeError):
    """A worker of a :class:`ShardedTask` failed (raised, died or timed out).

    Attributes:
        rank: Index of the worker.
        pid: Its process id.
        worlds: Its global world range ``(first, end)``.
        exitcode: Its exit code (negative: killed by that signal), ``None`` if it was still running.
        worker_traceback: The traceback text the worker sent, or ``""``.
    """

    def __init__(
        self,
        rank: int,
        pid: int | None,
        worlds: tuple[int, int],
        what: str,
        exitcode: int | None,
        worker_traceback: str = "",
    ):
        self.rank, self.pid, self.worlds, self.exitcode = rank, pid, worlds, exitcode
        self.worker_traceback = worker_traceback
        if exitcode is not None and exitcode < 0:
            try:
                code = f"exit code {exitcode} ({signal.Signals(-exitcode).name})"
            except ValueError:
                code = f"exit code {exitcode}"
        else:
            code = f"exit code {exitcode}" if exitcode is not None else "still running"
        msg = f"ShardedTask worker {rank} (pid {pid}, worlds [{worlds[0]}, {worlds[1]})) {what}; {code}"
        if worker_traceback:
            msg += "\n--- worker traceback ---\n" + worker_traceback.rstrip()
        super().__init__(msg)


def resolve_workers(workers: int) -> int:
    """Number of workers for a ``--workers`` value: ``0`` means one per CPU core available to this process."""
    if workers < 0:
        raise ValueError(f"workers must be >= 0 (0 = one per CPU core), got {workers}")
    if workers == 0:
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except AttributeError:  # not Linux
            return max(1, os.cpu_count() or 1)
    return workers


def shard_sizes(num_envs: int, workers: int) -> list[int]:
    """Worlds per worker: contiguous slices as equal as possible, the larger ones first."""
    if workers < 1 or num_envs < workers:
        raise ValueError(f"cannot split {num_envs} worlds over {workers} workers (need 1 <= workers <= num_envs)")
    q, r = divmod(num_envs, workers)
    return [q + (k < r) for k in range(workers)]


# ---------------------------------------------------------------------------------------------------- worker
def _worker_main(rank: int, cfg: LocomotionConfig, first: int, bufs: dict, conn, fault_step: int | None) -> None:
    """Body of worker ``rank``: build its task on worlds ``[first, first + cfg.num_envs)`` and serve steps."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it then closes us
    try:
        import torch

        torch.set_num_threads(1)  # the physics is single-threaded Warp; torch only copies here
        from dqwarp.warp_setup import init_warp

        init_warp()  # one banner, module-load log and CUDA-driver warning per worker is noise
        from dqwarp.solver_warnings import print_each, solver_warnings
        from dqwarp.tasks.locomotion import LocomotionTask

        # the worker's mujoco_warp warnings: printed as they happen if the parent's command is verbose (the
        # environment says so), else one summary line when the worker quits
        summary = contextlib.ExitStack()
        summary.enter_context(solver_warnings(f"sharded worker {rank}", verbose=print_each()))
        task = LocomotionTask(cfg)
        rows = slice(first, first + cfg.num_envs)
        mine = {name: t[rows] for name, t in bufs.items()}
        outputs = (
            (mine["policy"], task.obs["policy"]),
            (mine["history"], task.obs["history"]),
            (mine["privileged"], task.obs["privileged"]),
            (mine["rewards"], task.rewards_t),
            (mine["dones"], task.dones_t),
            (mine["time_outs"], task.time_outs_t),
            (mine["episode_length"], task.episode_length_buf),
            (mine["reward_terms"], task.reward_terms_t),
            (mine["commands"], task.commands_t),
            (mine["ee_goal"], task.ee_goal_t),
            (mine["terrain_level"], task.terrain_level_t),
        )

        def publish() -> None:
            for dst, src in outputs:
                dst.copy_(src)

        publish()
        conn.send_bytes(_READY)
        steps = 0
        while True:
            try:
                cmd = conn.recv_bytes()
            except EOFError:  # the parent is gone
                break
            if cmd == _STEP:
                if fault_step is not None and steps == fault_step:
                    raise RuntimeError(f"fault injected into worker {rank} at step {steps}")
                # the parent may have rewritten the episode lengths (rsl-rl randomises episode starts)
                task.episode_length_buf.copy_(mine["episode_length"])
                task.step(mine["actions"])
                publish()
                steps += 1
                conn.send_bytes(_DONE)
            elif cmd == _QUIT:
                break
            else:
                raise RuntimeError(f"unknown command {cmd!r}")
        summary.close()
    except BaseException:  # report everything, SystemExit included, to the parent
        try:
            conn.send_bytes(_ERROR + traceback.format_exc().encode("utf-8", "replace"))
        except OSError:
            pass
        _exit(1)
    _exit(0)


def _exit(code: int) -> None:
    """Leave without the interpreter's teardown: it takes seconds with Warp and mujoco_warp loaded, and after an
    error their state may be broken. Nothing of the worker's needs saving."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # a closed stream
            pass
    os._exit(code)


# ---------------------------------------------------------------------------------------------------- parent
def _shutdown(procs: list, conns: list, timeout_s: float = 10.0) -> None:
    """Ask every worker to quit, then terminate and kill the stragglers; reap them all and close the pipes."""
    for conn in conns:
        try:
            conn.send_bytes(_QUIT)
        except (OSError, ValueError):
            pass
    deadline = time.monotonic() + timeout_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            p.terminate()
            p.join(2.0)
        if p.is_alive():
            p.kill()
            p.join()
    for conn in conns:
        conn.close()
    for p in procs:
        try:
            p.close()
        except ValueError:
            pass
    procs.clear()
    conns.clear()


class ShardedTask:
    """The low-level task over ``workers`` processes; an rsl-rl ``VecEnv`` (see the module docstring).

    Args:
        cfg: The task configuration of all worlds (``cfg.num_envs`` in total; ``cfg.device`` must be ``"cpu"``).
        workers: Number of worker processes (``0``: one per CPU core); at most ``cfg.num_envs``.
        start_timeout_s: Longest wait for the workers to build their tasks [s].
        step_timeout_s: Longest wait for one step of every worker [s].
        start_method: ``"spawn"`` or ``"forkserver"`` (Warp and mujoco_warp are initialised in each worker).
        fault_injection: Testing only: ``(rank, step)`` makes that worker raise at that step.

    Attributes (as on ``LocomotionTask``): ``num_envs``, ``num_actions``, ``control_dt``, ``max_episode_length``,
    ``episode_length_buf`` (settable), ``device``, ``cfg``, ``cfg_dict``, ``reward_names``, ``obs``, ``extras``,
    ``rewards_t``, ``dones_t``, ``time_outs_t``, ``reward_terms_t``, ``commands_t``, ``ee_goal_t`` (read-only
    copies of the workers' commands and EE goals), ``common_step_counter``; plus ``workers``, ``shards``
    (``(first, count)`` per worker) and ``worker_pids``.
    """

    def __init__(
        self,
        cfg: LocomotionConfig,
        workers: int = 2,
        *,
        start_timeout_s: float = 900.0,
        step_timeout_s: float = 120.0,
        start_method: str = "spawn",
        fault_injection: tuple[int, int] | None = None,
    ):
        import torch
        import torch.multiprocessing as tmp
        from tensordict import TensorDict

        from dqwarp.kernels import locomotion as kl

        if str(cfg.device) != "cpu":
            raise ValueError(f"ShardedTask runs on the CPU (one process per core); got device {cfg.device!r}")
        if cfg.world_offset < 0:
            raise ValueError(f"world_offset must be >= 0, got {cfg.world_offset}")
        if start_method not in ("spawn", "forkserver"):
            raise ValueError(f"start_method must be 'spawn' or 'forkserver' (not fork), got {start_method!r}")
        self._procs: list = []
        self._conns: list = []
        self._closed = False
        self._failure: WorkerError | None = None
        self.workers = resolve_workers(workers)
        sizes = shard_sizes(cfg.num_envs, self.workers)
        firsts = [sum(sizes[:k]) for k in range(self.workers)]
        self.shards: tuple[tuple[int, int], ...] = tuple(zip(firsts, sizes, strict=True))
        """``(first global world, count)`` of each worker (global = relative to ``cfg.world_offset``)."""

        self.cfg = cfg
        self.cfg_dict = dataclasses.asdict(cfg)
        self.num_envs = n = cfg.num_envs
        self.num_actions = kl.N_LEG
        self.control_dt = 0.02
        self.max_episode_length = int(round(cfg.episode_s / self.control_dt))
        self.reward_names = reward_weights(cfg.reward_terms)[0]
        self.device = "cpu"
        self.step_timeout_s = step_timeout_s
        self.common_step_counter = 0

        f32 = torch.float32
        shapes = {
            "actions": ((n, kl.N_LEG), f32),
            "policy": ((n, kl.PROPRIO_DIM), f32),
            "history": ((n, cfg.history_len * kl.PROPRIO_DIM), f32),
            "privileged": ((n, kl.PRIV_DIM), f32),
            "rewards": ((n,), f32),
            "dones": ((n,), torch.bool),
            "time_outs": ((n,), torch.bool),
            "episode_length": ((n,), torch.int32),
            "reward_terms": ((n, len(self.reward_names)), f32),
            "commands": ((n, 2), f32),
            "ee_goal": ((n, 3), f32),
            "terrain_level": ((n,), torch.int32),
        }
        self._bufs = bufs = {name: torch.zeros(shape, dtype=dt).share_memory_() for name, (shape, dt) in shapes.items()}
        self.actions_t = bufs["actions"]
        self.rewards_t = bufs["rewards"]
        self.dones_t = bufs["dones"]
        self.time_outs_t = bufs["time_outs"]
        self.reward_terms_t = bufs["reward_terms"]
        self.commands_t = bufs["commands"]
        self.ee_goal_t = bufs["ee_goal"]
        self.terrain_level_t = bufs["terrain_level"]
        self._episode_length_t = bufs["episode_length"]
        self.obs = TensorDict(
            {"policy": bufs["policy"], "history": bufs["history"], "privileged": bufs["privileged"]},
            batch_size=[n],
            device="cpu",
        )
        self._obs_out = ObsSnapshots(self.obs)  # what get_observations() / step() return
        self.extras: dict = {"time_outs": self.time_outs_t, "log": {}}

        # the finalizer holds the process and pipe lists, not self: close() at gc and at interpreter exit
        self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._conns)
        ctx = tmp.get_context(start_method)
        try:
            for rank, (first, count) in enumerate(self.shards):
                wcfg = dataclasses.replace(cfg, num_envs=count, world_offset=cfg.world_offset + first)
                fault = fault_injection[1] if fault_injection is not None and fault_injection[0] == rank else None
                parent_end, child_end = ctx.Pipe(duplex=True)
                p = ctx.Process(
                    target=_worker_main,
                    args=(rank, wcfg, first, bufs, child_end, fault),
                    name=f"dqwarp-shard-{rank}",
                    daemon=True,
                )
                p.start()
                child_end.close()  # only the worker holds it now: its death closes the pipe
                self._procs.append(p)
                self._conns.append(parent_end)
            self._wait_all(_READY, start_timeout_s, "while building its task")
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ VecEnv
    @property
    def episode_length_buf(self):
        """Control steps since each world's episode start (N,) int32, in shared memory.

        Writes (assignment or in place) reach the workers' tasks before the next step."""
        return self._episode_length_t

    @episode_length_buf.setter
    def episode_length_buf(self, value) -> None:
        self._episode_length_t.copy_(value)

    @property
    def worker_pids(self) -> tuple[int | None, ...]:
        """Process ids of the workers (empty once closed)."""
        return tuple(p.pid for p in self._procs)

    def get_observations(self):
        """Current observations: a snapshot of the working buffers ``self.obs``, unchanged by the next ``step()``
        (see :mod:`dqwarp.tasks.obs_buffers`)."""
        return self._obs_out.publish()

    def step(self, actions):
        """One 20 ms control step of every world. Returns ``(obs, rewards (N,), dones (N,), extras)``.

        Raises:
            WorkerError: a worker raised, died or did not answer within ``step_timeout_s``.
        """
        self._check_open()
        self.actions_t.copy_(actions)
        try:
            for conn in self._conns:
                conn.send_bytes(_STEP)
            self._wait_all(_DONE, self.step_timeout_s, f"during step {self.common_step_counter}")
        except BaseException:  # a failed or interrupted step leaves the pipes out of step: shut down
            self.close()
            raise
        self.extras["log"] = step_log(self.reward_names, self.reward_terms_t, self.terrain_level_t)
        self.common_step_counter += 1
        return self._obs_out.publish(), self.rewards_t, self.dones_t, self.extras

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Stop and reap every worker (idempotent)."""
        self._closed = True
        self._finalizer()

    def __enter__(self) -> ShardedTask:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "failed" if self._failure else "closed" if self._closed else "running"
        return f"ShardedTask(num_envs={self.num_envs}, workers={self.workers}, shards={self.shards}, {state})"

    # ------------------------------------------------------------------ internals
    def _check_open(self) -> None:
        if self._failure is not None:
            raise RuntimeError(f"ShardedTask is closed after a worker failure: {self._failure}") from self._failure
        if self._closed:
            raise RuntimeError("ShardedTask is closed")

    def _wait_all(self, expected: bytes, timeout_s: float, phase: str) -> None:
        """Wait for ``expected`` from every worker; raise :class:`WorkerError` on the first failure."""
        from multiprocessing.connection import wait

        deadline = time.monotonic() + timeout_s
        pending = set(range(len(self._procs)))
        while pending:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self._fail(min(pending), f"did not answer within {timeout_s:g} s {phase}")
            handles = {}
            for r in pending:
                handles[self._conns[r]] = r
                handles[self._procs[r].sentinel] = r
            for h in wait(list(handles), remaining):
                r = handles[h]
                if r not in pending:
                    continue
                conn = self._conns[r]
                if h is not conn and not conn.poll():  # it exited with nothing left in its pipe
                    self._fail(r, f"died {phase}", exiting=True)
                try:
                    msg = conn.recv_bytes()
                except (EOFError, OSError):
                    self._fail(r, f"died {phase}", exiting=True)
                if msg == expected:
                    pending.discard(r)
                elif msg.startswith(_ERROR):
                    tb = msg[len(_ERROR) :].decode("utf-8", "replace")
                    self._fail(r, f"raised {phase}", tb, exiting=True)
                else:
                    self._fail(r, f"sent {msg[:20]!r} {phase} where {expected!r} was expected")

    def _fail(self, rank: int, what: str, tb: str = "", exiting: bool = False) -> None:
        p = self._procs[rank]
        if exiting:  # its pipe closes before it can be reaped: give it a moment so that its exit code is known
            p.join(5.0)
        err = WorkerError(rank, p.pid, self._global_range(rank), what, p.exitcode, tb)
        self._failure = err
        raise err

    def _global_range(self, rank: int) -> tuple[int, int]:
        first, count = self.shards[rank]
        off = self.cfg.world_offset
        return off + first, off + first + count
