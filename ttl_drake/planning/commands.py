"""The user's through-the-lens commands, and a source that plays them from the scenario's script.

A ``UserCommand`` is what the user does in the 3D preview (paper Fig. 5): set the virtual
camera (orbit = azimuth/elevation, zoom = field of view, distance), switch to subject-oriented
tracking, or hold. Fields left as None keep their previous value. The browser UI produces the same
message on the same port, so the scripted source and the UI are interchangeable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from ttl_drake.planning.messages import shared_when_copied
from ttl_drake.scenario import Hold, Track, View

VIEW, TRACK, HOLD = "view", "track", "hold"


@shared_when_copied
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
    """Plays the scenario's command script: each entry becomes the output at its time ``at``,
    counted from the vehicle's first engagement (0 in simulation; on a real vehicle, when it is
    first ours to fly, after any takeoff). Entries fall due only while the vehicle is engaged.

    .. pydrake_system::

        name: ScriptedUserCommands
        input_ports:
        - engagement (optional)
        output_ports:
        - user_command

    ``engagement``: [engaged, engaged_since] from the vehicle block; unconnected = engaged at 0.
    """

    # How often the script is checked [s]: the scenario's times are on this grid.
    POLL_PERIOD = 0.02

    def __init__(self, script: list[View | Track | Hold]):
        super().__init__()
        self._script = sorted(script, key=lambda e: e.at)
        self._engagement = self.DeclareVectorInputPort("engagement", 2)
        self._command = self.DeclareAbstractState(AbstractValue.Make(UserCommand()))
        # [entries played, time of the first engagement (NaN: not yet)].
        self._progress = self.DeclareDiscreteState(np.array([0.0, np.nan]))
        if self._script:
            self.DeclarePeriodicUnrestrictedUpdateEvent(self.POLL_PERIOD, 0.0, self._update)
        self.DeclareStateOutputPort("user_command", self._command)

    def _update(self, context, state):
        engaged, since = engagement_of(self._engagement, context)
        played, first = context.get_discrete_state(self._progress).get_value()
        if not engaged:
            return
        first = since if np.isnan(first) else first
        clock = context.get_time() - first
        i = int(played)
        while i < len(self._script) and self._script[i].at <= clock + 1e-9:
            state.get_mutable_abstract_state(self._command).set_value(command_from_script(self._script[i], i))
            i += 1
        state.get_mutable_discrete_state(self._progress).set_value([i, first])


def engagement_of(port, context) -> tuple[bool, float]:
    """(engaged, engaged_since) from an ``engagement`` input; unconnected: engaged since 0."""
    if not port.HasValue(context):
        return True, 0.0
    engaged, since = port.Eval(context)
    return bool(engaged > 0.5), float(since)
