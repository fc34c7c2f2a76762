"""The swarm: one OS process per UAV and a recorder, talking over Zenoh on the loopback (docs/design.md §12).

``rsdfm swarm`` (:mod:`rsdfm.swarm.launcher`) starts, with the ``spawn`` start method, one process per UAV
(:mod:`rsdfm.swarm.uav`) and one recorder (:mod:`rsdfm.swarm.recorder`), each a Zenoh peer that listens on
``tcp/127.0.0.1:<port>`` (or ``tls/…``) only and connects to the others' ports (no multicast scouting, no
gossip). They start together from signed heartbeats (:mod:`rsdfm.swarm.membership`), and every envelope
of a run is signed for its run id. Each UAV
runs the in-process session's agent (:class:`rsdfm.session.agent.UavAgent`) behind the session's
:class:`~rsdfm.session.link.Link` protocol (:class:`rsdfm.swarm.link.SwarmLink`), so with an ideal link and a
generous deadline it computes exactly the detections of ``rsdfm demo`` on the same frames.

Everything a process puts on the network is a signed envelope (``docs/wire-format.md`` §11) and everything
it takes off the network is verified against the swarm's roster before it is decoded; see
``docs/security.md`` for what that protects and what it does not.
"""
