"""Fault injectors for the arm world: the robustness experiments of the paper's title.

The paper's introduction asks that robot responders be "robust to failed sensors, frozen
actuators, misaligned cameras, and joint obstructions"; each of these is one small frozen
dataclass here. Faults are plain data: :func:`to_dict` / :func:`from_dict` turn them into
``{"kind": ..., ...}`` maps of plain types, so a Zenoh message can carry them, and
:func:`parse` accepts either form. The world applies them (``ArmWorld.set_faults`` at run
time, ``reset(options={"faults": [...]})`` at a reset); off by default.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Iterable

SENSOR_MODES = ("off", "on", "noisy")


@dataclass(frozen=True)
class FrozenJoint:
    """A frozen actuator: joint ``joint`` (0-based command index; 6 is the gripper) stops moving.

    Commands to it are ignored and its motor holds it at ``position`` (radians, or metres of
    finger travel for the gripper), or where it was when the fault was applied if ``None``.
    At a reset with a ``position`` the start pose puts the joint there.
    """

    joint: int
    position: float | None = None
    kind: str = "frozen_joint"

    def __post_init__(self):
        if not 0 <= int(self.joint) <= 6:
            raise ValueError(f"frozen joint must be a command index in [0, 6], got {self.joint}")


@dataclass(frozen=True)
class SensorFailure:
    """A failed sensor group (a Table I group other than the goal flag).

    ``mode`` "off": every channel of the group reads 0; "on": every channel reads 1; "noisy":
    each channel is flipped with probability ``rate`` at every reading. The goal flag cannot
    fail: it is how the task is defined (section II.C.1), so failing it would change the task.
    """

    group: str
    mode: str = "off"
    rate: float = 0.1
    kind: str = "sensor"

    def __post_init__(self):
        if self.mode not in SENSOR_MODES:
            raise ValueError(f"sensor failure mode must be one of {SENSOR_MODES}, got {self.mode!r}")
        if self.group == "goal":
            raise ValueError("the goal flag cannot fail: it defines the task")
        if not 0.0 <= float(self.rate) <= 1.0:
            raise ValueError(f"sensor noise rate must be in [0, 1], got {self.rate}")


@dataclass(frozen=True)
class CameraMisalignment:
    """The overhead camera knocked out of place: shifted by (``shift_x``, ``shift_y``) metres on
    the table and rotated by ``rotation`` radians about its view's centre."""

    shift_x: float = 0.0
    shift_y: float = 0.0
    rotation: float = 0.0
    kind: str = "camera"


@dataclass(frozen=True)
class Obstruction:
    """A fixed box in the workspace, centred at ``position`` (x, y, z metres, world frame) with
    ``half_extents`` (metres). It collides with the arm and the block. With ``visible`` false
    (the default, since the plan view shows "the arm or the block") it occludes what lies under
    it but its own pixels are inactive; with ``visible`` true its pixels are active too."""

    position: tuple[float, float, float] = (0.45, 0.2, 0.15)
    half_extents: tuple[float, float, float] = (0.05, 0.05, 0.15)
    visible: bool = False
    kind: str = "obstruction"

    def __post_init__(self):
        object.__setattr__(self, "position", tuple(float(v) for v in self.position))
        object.__setattr__(self, "half_extents", tuple(float(v) for v in self.half_extents))
        if len(self.position) != 3 or len(self.half_extents) != 3 or min(self.half_extents) <= 0:
            raise ValueError("an obstruction needs a 3-D position and three positive half extents")


Fault = FrozenJoint | SensorFailure | CameraMisalignment | Obstruction
FAULT_KINDS = {cls.kind: cls for cls in (FrozenJoint, SensorFailure, CameraMisalignment, Obstruction)}


def to_dict(fault: Fault) -> dict[str, Any]:
    out = dataclasses.asdict(fault)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


def from_dict(data: dict[str, Any]) -> Fault:
    if not isinstance(data, dict) or data.get("kind") not in FAULT_KINDS:
        raise ValueError(f"a fault is a map with 'kind' one of {sorted(FAULT_KINDS)}, got {data!r}")
    cls = FAULT_KINDS[data["kind"]]
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"unknown fields {sorted(unknown)} for fault {data['kind']!r}")
    try:
        return cls(**data)
    except TypeError as exc:
        raise ValueError(str(exc)) from exc


def parse(faults: Iterable[Fault | dict] | Fault | dict | None) -> tuple[Fault, ...]:
    """Faults from dataclasses, plain dicts, or a mix (``None`` means no fault)."""
    if faults is None:
        return ()
    if isinstance(faults, (dict, *FAULT_KINDS.values())):
        faults = [faults]
    out = tuple(f if isinstance(f, tuple(FAULT_KINDS.values())) else from_dict(f) for f in faults)
    if sum(isinstance(f, CameraMisalignment) for f in out) > 1:
        raise ValueError("one camera misalignment at a time")
    if sum(isinstance(f, Obstruction) for f in out) > 1:
        raise ValueError("one obstruction at a time")
    return out
