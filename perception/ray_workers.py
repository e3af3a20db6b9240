"""The camera estimator's render-and-perceive workers as Ray actors.

``CameraEstimator(..., engine="ray")`` deals its worlds to ``workers`` actors exactly as it
deals them to worker processes (world b to worker ``b % workers``): each actor holds one
pybullet scene and one perception pipeline, renders its worlds' frames and sends back only
L_hat, phi_hat and the detection (three numbers per follower; the images never leave the
actor). The actors are the processes' code run elsewhere, so the two engines give the same
estimates, bit for bit (tested).

The actors of one estimator are reserved together, as a placement group of ``workers``
bundles of one CPU packed on as few nodes as possible: an estimator starts only when all of
its renderers can, so estimators started at once (lf-bench's Ray tasks of a suite) queue
for whole gangs instead of each holding part of one and waiting for the rest. Packing
keeps a frame's round trip (poses out, estimates back, once per control step) on one node
where it fits.

Ray is an optional dependency (``pip install 'lf-env[distributed]'``); without it the
engine is a one-line error naming the extra. Without a running Ray (``ray.init`` or
``ray start``) a local one is started.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["RayRenderPool", "import_ray"]


def import_ray():
    """Ray, or a one-line RuntimeError naming the extra."""
    try:
        import ray
    except ImportError:
        raise RuntimeError(
            "render workers as Ray actors need Ray: pip install 'lf-env[distributed]' (or use "
            "engine='local')"
        ) from None
    return ray


class RayRenderPool:
    """``workers`` Ray actors, each an instance of ``renderer_cls(*args_of(w))``.

    Args:
        renderer_cls: The renderer class (the camera estimator's ``_Renderer``).
        workers: Number of actors (>= 1).
        args_of: ``w -> constructor args`` of actor ``w``.

    Raises:
        ValueError: the cluster has fewer CPUs than ``workers`` (the reservation could
            never be met).
        RuntimeError: Ray is missing, or an actor failed to start.
    """

    def __init__(self, renderer_cls: type, workers: int, args_of: Callable[[int], tuple]):
        ray = import_ray()
        from ray.util.placement_group import placement_group, remove_placement_group
        from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

        if not ray.is_initialized():
            ray.init(include_dashboard=False, log_to_driver=False)
        self._ray = ray
        self._remove = remove_placement_group
        cpus = ray.cluster_resources().get("CPU", 0.0)
        if workers > cpus:
            raise ValueError(
                f"{workers} render actors need {workers} CPUs, but the Ray cluster has "
                f"{cpus:g}; ask for at most {int(cpus)} workers"
            )
        self.actors: list[Any] = []
        self._group = placement_group([{"CPU": 1}] * workers, strategy="PACK")
        try:
            ray.get(self._group.ready())
            remote = ray.remote(num_cpus=1, max_restarts=0)(renderer_cls)
            for w in range(workers):
                strategy = PlacementGroupSchedulingStrategy(
                    placement_group=self._group, placement_group_bundle_index=w
                )
                self.actors.append(remote.options(scheduling_strategy=strategy).remote(*args_of(w)))
            self._get([actor.__ray_ready__.remote() for actor in self.actors])
        except BaseException:
            self.close()
            raise

    def _get(self, refs: Sequence[Any]) -> list:
        ray = self._ray
        try:
            return ray.get(list(refs))
        except ray.exceptions.RayTaskError as exc:
            raise RuntimeError(f"render worker failed: {exc.cause!r}") from None
        except ray.exceptions.RayActorError as exc:
            raise RuntimeError(f"a render worker (Ray actor) died: {exc}") from None

    def call(self, what: str, args: Sequence[tuple]) -> list:
        """``getattr(actor_w, what)(*args[w])`` on every actor at once; their results."""
        return self._get(
            [getattr(actor, what).remote(*a) for actor, a in zip(self.actors, args, strict=True)]
        )

    def close(self) -> None:
        """Stop the actors and free their reservation (idempotent)."""
        ray = self._ray
        for actor in self.actors:
            try:
                ray.get(actor.close.remote(), timeout=30)
            except Exception:  # noqa: BLE001 - the actor may already be gone
                pass
            ray.kill(actor)
        self.actors = []
        group, self._group = getattr(self, "_group", None), None
        if group is not None:
            self._remove(group)
