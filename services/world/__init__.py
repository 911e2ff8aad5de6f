"""The Worlds (section II.A.3), by name: ``make_world("arm")``, ``make_world("planar")``,
``make_world("grid1d")`` (BECCA's 1-D grid task) and ``make_world("gym:<id>")`` (a
Gymnasium task with discrete observations and actions; ``gym_world.py``)."""

from __future__ import annotations

WORLDS = {
    "arm": ("slearn.services.world.arm", "ArmWorld", "ArmConfig"),
    "planar": ("slearn.services.world.planar", "PlanarArmWorld", "PlanarConfig"),
    "grid1d": ("slearn.services.world.grid1d", "Grid1DWorld", "Grid1DConfig"),
}
GYM_PREFIX = "gym:"
"""``gym:<id>`` names any Gymnasium task (``GymConfig.env_id``)."""


def world_name(name: str) -> str:
    """``name`` if it names a World (for argparse ``type=``), else a ``ValueError``."""
    if name in WORLDS or (name.startswith(GYM_PREFIX) and len(name) > len(GYM_PREFIX)):
        return name
    raise ValueError(f"unknown world {name!r}; known: {', '.join(WORLDS)}, {GYM_PREFIX}<gymnasium id>")


def make_world(name: str, seed: int | None = None, **config):
    """A World by name; keyword arguments override fields of its config dataclass."""
    import importlib

    if world_name(name).startswith(GYM_PREFIX):
        from slearn.services.world.gym_world import GymConfig, GymWorld

        return GymWorld(GymConfig(env_id=name[len(GYM_PREFIX):], **config), seed=seed)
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
