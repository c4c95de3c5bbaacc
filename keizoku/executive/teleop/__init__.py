"""Teleoperation: the operator's command vocabulary, command lifecycles, autonomy levels and the
supervisor that arbitrates operator commands in the executive (the link is ``keizoku.executive.link``)."""
