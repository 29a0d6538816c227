"""Live Foxglove: the recording's Foxglove channels over the Foxglove WebSocket protocol
(``riskspace serve --foxglove-port P``): :mod:`app.foxglove.live`."""
