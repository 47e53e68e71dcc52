"""The user's through-the-lens commands, and a source that plays them from the scenario's script.

A ``UserCommand`` is what the user does in the 3D preview (paper Fig. 5): set the virtual
camera (orbit = azimuth/elevation, zoom = field of view, distance), switch to subject-oriented
tracking, or hold. Fields left as None keep their previous value. The browser UI produces the same
message on the same port, so the scripted source and the UI are interchangeable.
"""

from __future__ import annotations

from dataclasses import dataclass

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from ttl_drake.scenario import Hold, Track, View

VIEW, TRACK, HOLD = "view", "track", "hold"


@dataclass(frozen=True)
class UserCommand:
    """One user action. Angles in degrees as the user sees them; frame o of ``viewpoint.py``
    (azimuth 0 = where the real camera was when the subject was first localized)."""

    mode: str = VIEW
    azimuth_deg: float | None = None
    elevation_deg: float | None = None
    distance: float | None = None  # m at the model's (estimated) scale
    zoom: float | None = None  # field-of-view factor: 2 halves tan(fov/2)
    command_id: int = -1  # increments with every new command; -1 = none yet
    time: float = float("nan")


def command_from_script(entry: View | Track | Hold, command_id: int) -> UserCommand:
    if isinstance(entry, View):
        return UserCommand(
            VIEW, entry.azimuth_deg, entry.elevation_deg, entry.distance, entry.zoom, command_id, entry.at
        )
    return UserCommand(TRACK if isinstance(entry, Track) else HOLD, command_id=command_id, time=entry.at)


class ScriptedUserCommands(LeafSystem):
    """Plays the scenario's command script: each entry becomes the output at its time ``at``.

    .. pydrake_system::

        name: ScriptedUserCommands
        output_ports:
        - user_command
    """

    def __init__(self, script: list[View | Track | Hold]):
        super().__init__()
        self._script = sorted(script, key=lambda e: e.at)
        self._command = self.DeclareAbstractState(AbstractValue.Make(UserCommand()))
        for i, entry in enumerate(self._script):
            # One timed event per entry: exact times, nothing polled.
            self.DeclarePeriodicUnrestrictedUpdateEvent(1e9, entry.at, self._make_update(i))
        self.DeclareStateOutputPort("user_command", self._command)

    def _make_update(self, i):
        def update(context, state):
            state.get_mutable_abstract_state(self._command).set_value(command_from_script(self._script[i], i))

        return update
