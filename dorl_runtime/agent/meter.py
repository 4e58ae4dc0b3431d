"""Message and payload-byte counters per key, per EPOS phase and per iteration.

Bytes are the application payload as handed to Zenoh (envelope included); what actually
crossed the network, with Zenoh's framing and TCP/IP headers, is measured separately from the
sockets (dorl_runtime.swarm.wirebytes).
"""

from __future__ import annotations

from collections import defaultdict


class Meter:
    def __init__(self) -> None:
        self.sent_by_key: dict[str, list[int]] = defaultdict(lambda: [0, 0])
        self.recv_by_key: dict[str, list[int]] = defaultdict(lambda: [0, 0])
        self.sent_by_phase: dict[str, list[int]] = defaultdict(lambda: [0, 0])
        self.sent_by_iteration: dict[int, list[int]] = defaultdict(lambda: [0, 0])
        self.rejected: dict[str, int] = defaultdict(int)

    def sent(self, key: str, phase: str, iteration: int, nbytes: int) -> None:
        for table, k in (
            (self.sent_by_key, key),
            (self.sent_by_phase, phase),
            (self.sent_by_iteration, iteration),
        ):
            row = table[k]
            row[0] += 1
            row[1] += nbytes

    def received(self, key: str, nbytes: int) -> None:
        row = self.recv_by_key[key]
        row[0] += 1
        row[1] += nbytes

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    @property
    def messages_sent(self) -> int:
        return sum(r[0] for r in self.sent_by_phase.values())

    @property
    def bytes_sent(self) -> int:
        return sum(r[1] for r in self.sent_by_phase.values())

    def snapshot(self) -> dict:
        """Plain dict for a report message (msgpack/JSON friendly)."""
        return {
            "messages": self.messages_sent,
            "bytes": self.bytes_sent,
            "by_key": {k: list(v) for k, v in self.sent_by_key.items()},
            "by_phase": {k: list(v) for k, v in self.sent_by_phase.items()},
            "by_iteration": {str(k): list(v) for k, v in sorted(self.sent_by_iteration.items())},
            "received": {k: list(v) for k, v in self.recv_by_key.items()},
            "rejected": dict(self.rejected),
        }

    def reset(self) -> None:
        self.__init__()
