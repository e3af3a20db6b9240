"""The camera estimator: the perception pipeline on rendered RGB-D frames, as an lf_env
:class:`~lf_env.estimation.Estimator`.

``estimator="camera"`` (registered as an entry point of the group ``lf_env.estimators``, so
lf_env finds it without importing perception) makes any lf_env world -- ``LeaderFollower-v0``,
the native vector env, the PettingZoo env, lf-bench's batched protocol -- estimate through
this pipeline, with the same observation space and info keys as the surrogate:

1. each frame, every follower's RGB-D camera is rendered at the World's poses in a pybullet
   scene (:class:`lf_env.bullet.CameraRig`; each world has its own episode appearance and
   image noise, seeded from the world's seed exactly as ``LeaderFollowerCamera-v0`` seeds
   its ``np_random``: the same seed gives the same images as that env under the same
   actions);
2. :class:`perception.pipeline.PerceptionPipeline` runs on the batch (colour detector,
   bearing network, range from depth);
3. the seam (:class:`lf_env.estimation.FrameEstimator`) does the rest: the frame schedule
   and latency, alpha_hat from that frame's IMU and broadcast headings, hold-last-valid.

Rendering: one scene per worker process, reposed (and recoloured) for each world in turn;
at each reset every distinct seed goes, with all its worlds, to the worker with the fewest
worlds, so worlds seeded alike share a worker. Each worker runs the pipeline on its
worlds (the network batched, torch on one thread) and sends back only L_hat, phi_hat and
the detection. Memory is one scene per worker whatever the number of worlds.

Twins: a frame is a function of the poses, the world's generator state and its appearance.
Worlds started from one seed together (the protocol's trials: every method runs the same
seeds, paired) have equal generators and appearances, and until their closed loops part
(a shield first changes an action) they are at equal poses too: such a frame is rendered
and perceived once, and the twins' generators are set to where the rendering world's went.
Each world's estimates are those it gets alone (``tests/test_camera_workers.py``); the
counters report the frames served this way (``shared_frames``). Workers are
forked, or spawned when torch is already imported in the caller (a script then needs the
usual ``if __name__ == "__main__":`` guard). With ``engine="ray"`` the workers are Ray
actors instead (:mod:`perception.ray_workers`), on this machine or across a cluster, with the
same deal and the same code, so the same estimates. Results do not depend on the timing; the
network's batch composition depends on the worker count, which may change a float's last
bits (and in principle a tied argmax).

Chains: follower 1 looks for the leader's look (a ROSbot), follower k >= 2 for a
follower's (a Jackal) (:func:`perception.detector.predecessor_types`); the detector and the
bearing network are told which, per image. Weights that know the leader only (the v1
bearing weights) raise a ValueError for a chain at the first frame.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from lf_env.config import WorldConfig
from lf_env.estimation import IMU_FIELDS, FrameEstimator, GroundTruth

__all__ = ["CameraEstimator", "ENGINES", "default_workers"]

#: Where the render workers run: local processes, or Ray actors.
ENGINES = ("local", "ray")


def default_workers(num_worlds: int) -> int:
    """Render workers for ``num_worlds`` worlds: 0 (in process) for one world, else as
    many as this process may use cores (at most one per world)."""
    if num_worlds == 1:
        return 0
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, num_worlds))


def keep_freed_memory() -> bool:
    """Let this process's allocator keep the memory it frees (glibc only; True if set).

    The pipeline's activations are megabytes per batch; by default glibc hands such blocks
    to the kernel when they are freed and faults fresh zeroed pages in at the next batch.
    That cost two render workers side by side an eighth of their perception time
    (``benchmarks/bench_camera.py``, ``worker.perceive_ratio`` 0.87), a third beside a
    training job (0.68), and the full-size camera protocol 11 min of system time (37 s
    with this). Blocks up to 32 MiB (glibc's largest threshold) then come from the heap,
    and the heap is never trimmed. Called in render workers only (they own their
    process); a caller's process is left alone.
    """
    import ctypes
    import ctypes.util

    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    trim = mallopt(m_trim_threshold, ctypes.c_int(2**31 - 1))
    mmap = mallopt(m_mmap_threshold, ctypes.c_int(32 * 2**20))
    return bool(trim and mmap)


class _Renderer:
    """One scene + pipeline serving a fixed set of worlds (in a worker or in process)."""

    @property
    def pipeline(self):
        """The perception pipeline, built at its first use."""
        if not self._built:
            self._pipeline = self._pipeline_class(self._camera, self._pipeline)
            self._built = True
        return self._pipeline

    def __init__(
        self, world: WorldConfig, count: int, render_config, pipeline, threads, own_process
    ) -> None:
        from lf_env.bullet import CameraRig, RenderConfig
        from perception.detector import predecessor_types
        from perception.pipeline import PerceptionPipeline, PipelineConfig

        # A worker process owns its torch: set the threads once. In the caller's process
        # they are set around each inference only, and restored.
        self.threads = None if own_process else threads
        if own_process and threads is not None:
            import torch

            torch.set_num_threads(threads)
        if own_process:
            keep_freed_memory()
        self.render = render_config or RenderConfig()
        self.rig = CameraRig(world, self.render)
        # A pipeline to build is built at the first frame, not here: an env made in a process
        # that then forks (Gymnasium's async vector env makes one to read its spaces) must
        # not have started torch's thread pools, which deadlock in the forked children.
        self._camera = world.camera
        self._pipeline = pipeline
        self._built = pipeline is not None and not isinstance(pipeline, PipelineConfig)
        self._pipeline_class = PerceptionPipeline
        self.n = world.num_followers
        self.types = predecessor_types(self.n)
        self.rngs: list[Any] = [None] * count
        self.appearances: list[Any] = [None] * count
        # Twins: worlds whose generator states and appearances are equal, because they were
        # started from the same seed together and have drawn the same frames since. A group
        # id per world; -1 before its first episode.
        self.twin = np.full(count, -1, dtype=np.int64)
        self._next_twin = 0
        self._painted: int | None = None
        self.counters = {
            "frames": 0, "shared_frames": 0, "calls": 0, "render_s": 0.0, "perceive_s": 0.0
        }  # fmt: skip

    def _new_twins(self, count: int) -> np.ndarray:
        ids = np.arange(self._next_twin, self._next_twin + count, dtype=np.int64)
        self._next_twin += count
        return ids

    def start(self, local: Sequence[int], seeds: Sequence[int | None]) -> None:
        """New episodes: as ``LeaderFollowerCameraEnv.reset(seed)``, the generator from the
        seed (or on from the current one), then the episode's appearance from it."""
        from gymnasium.utils import seeding

        from lf_env.bullet import sample_appearance

        by_seed: dict[int, int] = {}
        for r, seed in zip(local, seeds, strict=True):
            r = int(r)
            if seed is not None or self.rngs[r] is None:
                self.rngs[r] = seeding.np_random(None if seed is None else int(seed))[0]
            self.appearances[r] = sample_appearance(
                self.rngs[r], self.render.scene, self.render.image, self.n
            )
            # Worlds seeded alike in one call are twins; a world going on from its own
            # generator is alone.
            if seed is None:
                self.twin[r] = self._new_twins(1)[0]
            else:
                if int(seed) not in by_seed:
                    by_seed[int(seed)] = int(self._new_twins(1)[0])
                self.twin[r] = by_seed[int(seed)]
            if self._painted == r:
                self._painted = None

    def measure(self, local: np.ndarray, poses: np.ndarray):
        """Local worlds ``[k]``, poses ``[k, N+1, 3]`` -> ``(l_hat, phi_hat, valid, phi_box)``,
        each ``[k, N]`` (``phi_box``: the bearing of the detector's box centre, a diagnostic)."""
        k, n = len(local), self.n
        if k == 0:
            empty = np.zeros((0, n))
            return empty, empty.copy(), np.zeros((0, n), dtype=bool), empty.copy()
        local = np.asarray(local, dtype=np.int64)
        poses = np.asarray(poses, dtype=float)
        # A frame depends only on the poses, the world's generator state and its appearance:
        # twins at the same poses see the same frame. It is rendered and perceived once, and
        # each twin's generator is set to where the rendering one's went (as if it had drawn
        # the frame itself). Twins at different poses stop being twins.
        keys: dict[tuple[int, bytes], int] = {}
        first: list[int] = []  # per distinct frame, the position in local that renders it
        which = np.empty(k, dtype=np.int64)  # per world, its distinct frame
        for j, r in enumerate(local):
            key = (int(self.twin[r]), poses[j].tobytes())
            if key not in keys:
                keys[key] = len(first)
                first.append(j)
            which[j] = keys[key]
        u = len(first)
        self.twin[local] = self._new_twins(u)[which]
        h, w = self.rig.camera.height, self.rig.camera.width
        rgb = np.empty((u * n, h, w, 3), dtype=np.uint8)
        depth = np.empty((u * n, h, w), dtype=np.float32)
        t0 = time.perf_counter()
        # Frames in the order of the first camera's heading: consecutive views then see
        # much the same, so the scene changes little between them (what it leaves out of
        # each, lf_env.bullet.Scene). Each lands in its place of the batch all the same.
        for f in np.argsort(np.mod(poses[first, 1, 2], 2 * np.pi), kind="stable").tolist():
            j = first[f]
            r = int(local[j])
            if self._painted != r:
                self.rig.appearance = self.appearances[r]
                self.rig.scene.apply_appearance(self.appearances[r])
                self._painted = r
            for i, frame in enumerate(self.rig.capture(poses[j], self.rngs[r])):
                rgb[f * n + i] = frame.rgb
                depth[f * n + i] = frame.depth
        for j, r in enumerate(local):
            lead = int(local[first[which[j]]])
            if lead != r:
                self.rngs[r].bit_generator.state = self.rngs[lead].bit_generator.state
        t1 = time.perf_counter()
        # alpha_hat is the seam's (from the frame's headings), so the pipeline's is unused.
        zeros = np.zeros(u * n)
        types = np.tile(self.types, u)
        if self.threads is None:
            res = self.pipeline.run(rgb, depth, zeros, zeros, types)
        else:
            import torch

            before = torch.get_num_threads()
            torch.set_num_threads(self.threads)
            try:
                res = self.pipeline.run(rgb, depth, zeros, zeros, types)
            finally:
                torch.set_num_threads(before)
        c = self.counters
        c["frames"] += u * n
        c["shared_frames"] += (k - u) * n
        c["calls"] += 1
        c["render_s"] += t1 - t0
        c["perceive_s"] += time.perf_counter() - t1
        phi_box = np.where(res.boxes[:, 0] >= 0, res.phi_box, np.nan)
        return (
            res.x_hat[:, 0].reshape(u, n)[which],
            res.x_hat[:, 2].reshape(u, n)[which],
            res.valid.reshape(u, n)[which],
            phi_box.reshape(u, n)[which],
        )

    def stats(self) -> dict[str, float]:
        """Work done so far: frames rendered and perceived, calls, seconds of each."""
        return dict(self.counters)

    def close(self) -> None:
        self.rig.close()


def _worker(conn, world: WorldConfig, count: int, render_config, pipeline, threads) -> None:
    import signal

    # Ctrl-C is the parent's: it stops this worker through close() (or the pipe's end).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        renderer = _Renderer(world, count, render_config, pipeline, threads, own_process=True)
        conn.send(("ok", None))
    except BaseException as exc:  # noqa: BLE001 - report to the parent, then stop
        conn.send(("error", repr(exc)))
        return
    try:
        while True:
            msg = conn.recv()
            if msg is None:
                break
            what, args = msg
            try:
                conn.send(("ok", getattr(renderer, what)(*args)))
            except BaseException as exc:  # noqa: BLE001
                conn.send(("error", repr(exc)))
    finally:
        renderer.close()
        conn.close()


class CameraEstimator(FrameEstimator):
    """The perception pipeline on rendered RGB-D frames (see the module docstring).

    Args:
        config: The world's configuration (any number of followers).
        num_worlds: B.
        workers: Render workers (None: :func:`default_workers`, one per core; 0: in this
            process).
        engine: What a worker is: ``"local"`` (a local process) or ``"ray"`` (a Ray
            actor, one CPU each, reserved together; needs ``lf-env[distributed]``).
        render_config: A :class:`lf_env.bullet.RenderConfig` (appearance, RGB-D noise).
        pipeline: A :class:`perception.pipeline.PipelineConfig` (choices of the pipeline,
            e.g. the box-centre bearing or the paper's full-box range), or, in process
            only (``workers=0``), a built :class:`~perception.pipeline.PerceptionPipeline`.
        torch_threads: Threads of each pipeline's torch inference (default 1: the network
            is small and the batches per frame are too, so more threads mostly contend;
            None leaves torch's setting alone). In this process the setting is applied
            around each inference and restored.

    Attributes:
        last_phi_box: ``[B, N]`` bearing of the detector's box centre in each world's latest
            measured frame (NaN where nothing was detected or nothing measured): a
            diagnostic for error analyses (``perception.analysis``).

    Raises:
        ValueError: a bad worker count or engine, a pipeline object with workers, or more
            Ray actors than the cluster has CPUs.
        perception.weights_file.WeightsError: a network's weights are missing or
            corrupted.
        RuntimeError: a render worker failed to start or died, or Ray is missing.
    """

    name = "camera"
    sensor_fields = IMU_FIELDS

    def __init__(
        self,
        config: WorldConfig,
        num_worlds: int,
        *,
        workers: int | None = None,
        render_config=None,
        pipeline=None,
        torch_threads: int | None = 1,
        engine: str = "local",
    ) -> None:
        super().__init__(config, num_worlds)
        from perception.pipeline import PipelineConfig

        self._pipeline, self._render_config = pipeline, render_config

        b = self.num_worlds
        workers = default_workers(b) if workers is None else workers
        if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 0:
            raise ValueError(f"workers must be an int >= 0, got {workers!r}")
        workers = min(int(workers), b)
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        if workers and pipeline is not None and not isinstance(pipeline, PipelineConfig):
            raise ValueError(
                "with worker processes, pipeline must be a PipelineConfig (each worker builds "
                f"its own pipeline); got {type(pipeline).__name__}; use workers=0 to pass a "
                "built pipeline"
            )
        if torch_threads is not None and (
            isinstance(torch_threads, bool)
            or not isinstance(torch_threads, (int, np.integer))
            or torch_threads < 1
        ):
            raise ValueError(f"torch_threads must be None or an int >= 1, got {torch_threads!r}")
        self.workers = workers
        self.engine = engine
        # Which worker renders each world (re-dealt at each start, see _start), and the
        # world's slot in its renderer (worlds dropped by keep leave their slots unused).
        self._owner = np.arange(b) % max(workers, 1)
        self._slot = np.arange(b)
        self.last_phi_box = np.full((b, config.num_followers), np.nan)
        self._local: _Renderer | None = None
        self._procs: list[Any] = []
        self._conns: list[Any] = []
        self._pool: Any = None
        if workers == 0:
            self._local = _Renderer(
                config, b, render_config, pipeline, torch_threads, own_process=False
            )
            return
        if engine == "ray":
            from perception.ray_workers import RayRenderPool

            def args_of(w: int) -> tuple:
                return config, b, render_config, pipeline, torch_threads, True

            self._pool = RayRenderPool(_Renderer, workers, args_of)
            return
        import multiprocessing as mp

        # fork is quick and needs no ``if __name__ == "__main__"`` guard in the caller's
        # script, but is unsafe once torch has started its thread pools: spawn then.
        method = "fork" if "torch" not in sys.modules and os.name == "posix" else "spawn"
        ctx = mp.get_context(method)
        try:
            for _ in range(workers):
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker,
                    args=(child, config, b, render_config, pipeline, torch_threads),
                    daemon=True,
                )
                proc.start()
                child.close()
                self._procs.append(proc)
                self._conns.append(parent)
            for conn in self._conns:
                self._recv(conn)
        except BaseException:
            self._stop()
            raise

    def world_fingerprint(self) -> dict[str, Any]:
        """The fingerprint of its world, with the pipeline's configuration, its weights'
        sha256 and the render configuration
        (:func:`perception.analysis.provenance.camera_world_fingerprint`)."""
        from perception.analysis.provenance import camera_world_fingerprint

        return camera_world_fingerprint(self.config, self._pipeline, self._render_config)

    @staticmethod
    def _recv(conn):
        try:
            status, payload = conn.recv()
        except EOFError:
            raise RuntimeError("a render worker died (out of memory?)") from None
        if status == "error":
            raise RuntimeError(f"render worker failed: {payload}")
        return payload

    def _call(self, what: str, rows: np.ndarray, extra) -> list:
        """Run ``what`` on every worker for its share of ``rows`` (global world indices; the
        renderers get their slots)."""
        if self._local is not None:
            return [(rows, self._local.__getattribute__(what)(self._slot[rows], *extra(rows)))]
        parts = [rows[self._owner[rows] == k] for k in range(self.workers)]
        if self._pool is not None:
            args = [(self._slot[mine], *extra(mine)) for mine in parts]
            return list(zip(parts, self._pool.call(what, args), strict=True))
        replies = self._exchange([(what, (self._slot[mine], *extra(mine))) for mine in parts])
        return list(zip(parts, replies, strict=True))

    def _exchange(self, requests: list) -> list:
        """Send one request to each worker's pipe and read their replies. An exchange cut
        short (Ctrl-C, a dead worker) leaves replies in the pipes, so it stops the workers
        before it raises: an estimator never reads a reply meant for another request."""
        try:
            for request, conn in zip(requests, self._conns, strict=True):
                conn.send(request)
            return [self._recv(conn) for conn in self._conns]
        except BaseException:
            self._stop()
            raise

    def _start(self, rows: np.ndarray, seeds: list[int | None], truth: GroundTruth) -> None:
        if self.workers:
            # Worlds seeded alike go to the same worker, which then renders their frames
            # once while their closed loops agree (twins, see _Renderer.measure): each
            # distinct seed goes, with all its worlds, to the worker with the fewest worlds
            # (a full reset deals the seeds in turn). A world going on from its own
            # generator stays where that generator is.
            groups: dict[int, list[int]] = {}
            for r, seed in zip(rows.tolist(), seeds, strict=True):
                if seed is not None:
                    groups.setdefault(int(seed), []).append(r)
            moving = np.zeros(self.num_worlds, dtype=bool)
            moving[[r for members in groups.values() for r in members]] = True
            load = np.bincount(self._owner[~moving], minlength=self.workers)
            for members in groups.values():
                k = int(np.argmin(load))
                self._owner[members] = k
                load[k] += len(members)
        by_row = dict(zip(rows.tolist(), seeds, strict=True))
        self._call("start", rows, lambda part: ([by_row[int(r)] for r in part],))

    def _keep(self, rows: np.ndarray) -> None:
        # A dropped world's slot in its renderer is left as it is, never used again.
        self._owner = self._owner[rows]
        self._slot = self._slot[rows]
        self.last_phi_box = self.last_phi_box[rows]

    def _measure(self, truth: GroundTruth, rows, noise):
        # ``truth`` holds the measured worlds in the order of ``rows`` (their global indices).
        rows = np.arange(self.num_worlds) if rows is None else np.asarray(rows)
        n = self.config.num_followers
        l_hat = np.full((rows.size, n), np.nan)
        phi_hat = np.full((rows.size, n), np.nan)
        valid = np.zeros((rows.size, n), dtype=bool)
        pos = {int(r): j for j, r in enumerate(rows)}
        last = self.last_phi_box.copy()

        def poses_of(part):
            return (truth.poses[[pos[int(r)] for r in part]],)

        for part, (lh, ph, ok, pb) in self._call("measure", rows, poses_of):
            at = [pos[int(r)] for r in part]
            l_hat[at], phi_hat[at], valid[at] = lh, ph, ok
            last[part] = pb
        self.last_phi_box = last
        return l_hat, phi_hat, valid

    def stats(self) -> dict[str, Any]:
        """Where the time went: ``frames`` rendered and perceived, ``shared_frames`` served
        by a twin's frame instead (see the module docstring), seconds spent rendering
        (``render_s``: posing, tiny renderer, RGB-D noise) and perceiving (``perceive_s``:
        the batched pipeline), summed over the render workers, and ``workers``: the same
        per worker (their seconds overlap in wall time)."""
        if self._local is not None:
            per = [self._local.stats()]
        elif self._pool is not None:
            per = self._pool.call("stats", [()] * self.workers)
        else:
            per = self._exchange([("stats", ())] * len(self._conns))
        total: dict[str, Any] = {k: sum(p[k] for p in per) for k in per[0]} if per else {}
        total["workers"] = per
        return total

    def close(self) -> None:
        """Stop the render workers (or close the in-process scene)."""
        self._stop()

    def _stop(self) -> None:
        if self._local is not None:
            self._local.close()
            self._local = None
        if self._pool is not None:
            self._pool.close()
            self._pool = None
        for conn in self._conns:
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5)
        for conn in self._conns:
            conn.close()
        self._procs, self._conns = [], []

    def __enter__(self) -> CameraEstimator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
