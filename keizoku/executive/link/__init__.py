"""The robot-operator link: signed command envelopes, the emulated DRC channels, compact telemetry,
the Zenoh transport, and the two ends (``keizoku robot`` and ``keizoku operator``)."""
