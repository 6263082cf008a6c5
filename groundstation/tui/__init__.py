"""The operator dashboard in the terminal (textual): live flights and log replay.

- :mod:`~groundstation.tui.app`: :class:`DashboardApp`, the screen and its keys;
- :mod:`~groundstation.tui.live`: the live source over ``OperatorControls``;
- :mod:`~groundstation.tui.replay`: snapshots of a flight log and the timeline;
- :mod:`~groundstation.tui.mapview`, :mod:`~groundstation.tui.plot`: the character
  drawings (pure);
- :mod:`~groundstation.tui.launch`: what ``groundstation tui`` runs.
"""
