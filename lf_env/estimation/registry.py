"""Estimators by name: the built-in ones, those registered at run time and those installed
through the ``lf_env.estimators`` entry point group; :func:`make_estimator` builds one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from lf_env.config import WorldConfig
from lf_env.estimation.builtin import NullEstimator, SurrogateEstimator
from lf_env.estimation.protocol import Estimator

__all__ = ["ENTRY_POINT_GROUP", "available_estimators", "make_estimator", "register_estimator"]


#: Entry point group searched by :func:`make_estimator` for estimators of other packages.
ENTRY_POINT_GROUP = "lf_env.estimators"


EstimatorFactory = Callable[..., Estimator]
_BUILTIN: dict[str, EstimatorFactory] = {
    "surrogate": SurrogateEstimator,
    "none": NullEstimator,
}
_REGISTERED: dict[str, EstimatorFactory] = {}


def register_estimator(name: str, factory: EstimatorFactory) -> None:
    """Make ``estimator=name`` build ``factory(config, num_worlds, **kwargs)``.

    Installed packages can do the same without code, with an entry point in the group
    :data:`ENTRY_POINT_GROUP` (``lf_env.estimators``) naming the factory.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"an estimator name must be a non-empty string, got {name!r}")
    if name in _BUILTIN:
        raise ValueError(f"{name!r} is a built-in estimator; choose another name")
    if not callable(factory):
        raise ValueError(f"factory must be callable, got {factory!r}")
    _REGISTERED[name] = factory


def _entry_points() -> dict[str, Any]:
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available_estimators() -> tuple[str, ...]:
    """Names ``estimator=`` accepts: built-in, registered and installed entry points."""
    names = [*_BUILTIN, *_REGISTERED]
    names += [n for n in sorted(_entry_points()) if n not in names]
    return tuple(names)


def make_estimator(
    spec: str | EstimatorFactory | Estimator,
    config: WorldConfig,
    num_worlds: int,
    **kwargs: Any,
) -> Estimator:
    """Build an estimator from a name, a factory or an instance.

    Args:
        spec: A name of :func:`available_estimators` (``"surrogate"``, ``"none"``,
            ``"camera"`` with the perception package installed, ...), a factory called as
            ``factory(config, num_worlds, **kwargs)``, or an estimator instance (used as it
            is; it must be built for ``num_worlds`` worlds).
        config: The world's configuration.
        num_worlds: B.
        **kwargs: Passed to the factory.

    Raises:
        ValueError: an unknown name (the message lists the available ones), or an instance
            for another number of worlds, or kwargs with an instance.
    """
    if isinstance(spec, str):
        factory = _BUILTIN.get(spec) or _REGISTERED.get(spec)
        if factory is None:
            eps = _entry_points()
            if spec not in eps:
                hint = (
                    " The camera estimator comes with the perception package: "
                    "pip install -e '.[perception]'."
                    if spec == "camera"
                    else ""
                )
                raise ValueError(
                    f"unknown estimator {spec!r}; available: {list(available_estimators())} "
                    f"(built in, registered, or entry points of group {ENTRY_POINT_GROUP!r})."
                    + hint
                )
            factory = eps[spec].load()
        return factory(config, num_worlds, **kwargs)
    is_instance = not isinstance(spec, type)  # a class has the methods too: it is a factory
    if (
        is_instance
        and callable(getattr(spec, "estimate", None))
        and callable(getattr(spec, "reset", None))
    ):
        if kwargs:
            raise ValueError(
                f"estimator_kwargs {sorted(kwargs)} were given with an estimator instance; "
                "pass them to its constructor instead"
            )
        if getattr(spec, "num_worlds", num_worlds) != num_worlds:
            raise ValueError(
                f"the estimator instance is built for {spec.num_worlds} worlds, the world has "
                f"{num_worlds}"
            )
        return spec  # type: ignore[return-value]
    if callable(spec):
        return spec(config, num_worlds, **kwargs)
    raise ValueError(
        "estimator must be a name, a factory (config, num_worlds, **kwargs) -> Estimator or "
        f"an Estimator instance, got {spec!r}"
    )
