"""Skeleton sources, in one place: everything that feeds validated ``skel/1`` frames into
riskspace, each in the module of its kind.

* :class:`UdpSource` (:mod:`app.skeleton.udp`) -- one ``skel/1`` JSON object per UDP datagram.
* :class:`OscSource` (:mod:`app.skeleton.osc`) -- the KinectV2-OSC layout, one message per joint.
* :class:`FileSource` (:mod:`app.skeleton.file`) -- an NDJSON file replayed at the pace of its
  ``t`` stamps (or as fast as possible), optionally looped; read by :mod:`app.skeleton.ndjson`.
* :class:`ApiSource` (:mod:`app.skeleton.api`) -- ``push(body)`` for ``POST /api/skeleton``.

What they share -- the sink ``sink(frame, received_s)``, the reject reasons, the threaded base
with its injectable clock -- is :mod:`app.skeleton.source_base`; the bounded intake of the
network sources (latest-frame-wins slots, ``t`` order, token buckets, the allow-list) is
:mod:`app.skeleton.intake`. The CLI's source specs (``file:PATH``, ``udp:HOST:PORT[?allow=IP,...]``,
...) are turned into these sources by :func:`app.inputs.make_source`, above this package.
"""

from __future__ import annotations

from app.skeleton.api import ApiSource
from app.skeleton.file import FileSource
from app.skeleton.intake import DEFAULT_MAX_RATE_HZ, AllowList, Intake
from app.skeleton.osc import OSC_STATES, OscSource
from app.skeleton.udp import UDP_BUFFER_BYTES, UdpSource

__all__ = ["UdpSource", "OscSource", "FileSource", "ApiSource", "OSC_STATES", "UDP_BUFFER_BYTES", "Intake", "AllowList",
           "DEFAULT_MAX_RATE_HZ"]
