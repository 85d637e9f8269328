"""A small model registry in the manner of timm: ``@register_model`` and :func:`create_model`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from afford._errors import InputError
from afford.label.affordances import TASK_NAMES, parse_tasks
from afford.models._base import AffordanceModel
from afford.models.heads import check_loss_mode


@dataclass(frozen=True)
class ModelEntry:
    """A registered model: its factory, native input size (pixels, square), a one-line note, and the
    smallest input its layers can take."""

    name: str
    factory: Callable[..., AffordanceModel]
    input_size: int
    note: str
    min_input_size: int = 32


_REGISTRY: dict[str, ModelEntry] = {}


def register_model(name: str, *, input_size: int, note: str = "", min_input_size: int = 32) -> Callable:
    """Decorator registering ``factory(*, tasks, input_size, loss, **kwargs) -> AffordanceModel`` as ``name``."""

    def deco(factory: Callable[..., AffordanceModel]) -> Callable[..., AffordanceModel]:
        if name in _REGISTRY and _REGISTRY[name].factory is not factory:
            raise ValueError(f"model {name!r} is already registered")
        _REGISTRY[name] = ModelEntry(name, factory, input_size, note or (factory.__doc__ or "").strip().split("\n")[0],
                                     min_input_size)
        return factory

    return deco


def list_models() -> list[str]:
    """Names of the registered models, in registration order."""
    return list(_REGISTRY)


def model_entry(name: str) -> ModelEntry:
    """The registry entry of ``name``; an unknown name raises :class:`InputError` listing the available ones."""
    if name not in _REGISTRY:
        raise InputError(f"unknown model {name!r}; available: {', '.join(_REGISTRY)}")
    return _REGISTRY[name]


def create_model(
    name: str,
    *,
    tasks: str | tuple[str, ...] | list[str] = TASK_NAMES,
    input_size: int | None = None,
    loss: str = "default",
    **kwargs,
) -> AffordanceModel:
    """Build a registered model.

    Parameters
    ----------
    name
        One of :func:`list_models`.
    tasks
        Task names or ``"all"``; one head per task, in canonical order.
    input_size
        Square input side in pixels; ``None`` takes the model's native size (227 for ``paper`` and
        ``seff-alexnet``).
    loss
        ``default`` or ``paper``: decides the heads' output sizes (see :mod:`afford.models.heads`).
    **kwargs
        Passed to the model's factory.

    Returns
    -------
    An :class:`AffordanceModel` taking float ``(N, 3, input_size, input_size)`` in [0, 1].
    """
    entry = model_entry(name)
    size = entry.input_size if input_size is None else int(input_size)
    if size < entry.min_input_size:
        raise InputError(f"input size {size} is too small for model {name!r} (at least {entry.min_input_size} pixels)")
    model = entry.factory(tasks=parse_tasks(tasks), input_size=size, loss=check_loss_mode(loss), **kwargs)
    model.registry_name, model.factory_kwargs = name, dict(kwargs)  # to rebuild it at another size (forward_gflops)
    return model
