"""The Worlds (section II.A.3), by name: ``make_world("arm")``, ``make_world("planar")``."""

from __future__ import annotations

WORLDS = {
    "arm": ("slearn.services.world.arm", "ArmWorld", "ArmConfig"),
    "planar": ("slearn.services.world.planar", "PlanarArmWorld", "PlanarConfig"),
}


def make_world(name: str, seed: int | None = None, **config):
    """A World by name; keyword arguments override fields of its config dataclass."""
    import importlib

    if name not in WORLDS:
        raise ValueError(f"unknown world {name!r}; known: {', '.join(WORLDS)}")
    module, cls, cfg = WORLDS[name]
    mod = importlib.import_module(module)
    conf = getattr(mod, cfg)(**config) if config else None
    return getattr(mod, cls)(config=conf, seed=seed)


def describe_world(name: str, **config) -> dict:
    """What the protocol exports about a World kind (layout, command space), by building one."""
    world = make_world(name, **config)
    try:
        return world.describe()
    finally:
        world.close()
