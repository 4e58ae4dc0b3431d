"""The swarm's key layout under `dorl/<swarm>/`.

    dorl/<swarm>/alive/<id>/<incarnation>   liveliness token of one agent process
    dorl/<swarm>/epos/<to>/<phase>/<from>   EPOS messages from agent <from> to agent <to> (up / down / view)
    dorl/<swarm>/share/<from>               all-to-all comparison mode: a plan shared with all
    dorl/<swarm>/ctl                        orchestrator → agents: start a run, stop
    dorl/<swarm>/report/<id>                agents → orchestrator: views, iterations, results
    dorl/<swarm>/world/ctl                  orchestrator → world: start an episode, stop
    dorl/<swarm>/world/episode              world → drones: an episode starts (public prior)
    dorl/<swarm>/world/sense/<drone>        the world's queryable: a drone's flight in, its readings back
    dorl/<swarm>/world/report               world → orchestrator: ground-truth periods and episodes
    dorl/<swarm>/world/alive/<incarnation>  liveliness token of the world service
    dorl/<swarm>/learn/transition/<drone>   drone → learner: one period's transition (no drone listens)
    dorl/<swarm>/learn/weights              learner → drones: a new version of the policy
    dorl/<swarm>/learn/latest               the learner's queryable: its newest weights (late joiners)
    dorl/<swarm>/learn/report               learner → orchestrator: versions published, drops, masks
    dorl/<swarm>/learn/alive/<incarnation>  liveliness token of the learner service

Point-to-point messages are puts on the receiver's own key, so the router forwards each one to
exactly one subscriber: a tree iteration costs 2·(U − 1) deliveries, not a broadcast.

Every key a process puts or queries on names that process last (`<from>`, `<drone>`, `<id>`, or
a key only one role writes), so the router's access control (agent/roles.py) can let each
process speak only as itself, and a receiver checks that the envelope's sender is the key's.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "dorl"
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
PHASES = ("up", "down")


def check_name(what: str, value: str) -> str:
    """Swarm names and agent ids become key chunks: no '/', '*', '$', '#', '?' or spaces."""
    if not _NAME.match(value):
        raise ValueError(f"{what} {value!r} must be 1-64 characters of letters, digits, '_' or '-'")
    return value


@dataclass(frozen=True, slots=True)
class Keys:
    swarm: str

    def __post_init__(self) -> None:
        check_name("swarm name", self.swarm)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.swarm}"

    def alive(self, agent: str, incarnation: int) -> str:
        return f"{self.prefix}/alive/{agent}/{incarnation}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/*/*"

    def epos(self, to: str, phase: str, sender: str) -> str:
        return f"{self.prefix}/epos/{to}/{phase}/{sender}"

    def epos_inbox(self, agent: str) -> str:
        return f"{self.prefix}/epos/{agent}/*/*"

    def share(self, agent: str) -> str:
        return f"{self.prefix}/share/{agent}"

    @property
    def share_all(self) -> str:
        return f"{self.prefix}/share/*"

    @property
    def ctl(self) -> str:
        return f"{self.prefix}/ctl"

    def report(self, agent: str) -> str:
        return f"{self.prefix}/report/{agent}"

    @property
    def report_all(self) -> str:
        return f"{self.prefix}/report/*"

    # -- the world service (a simulation's stand-in for physics; no real swarm has one) --------

    @property
    def world_ctl(self) -> str:
        return f"{self.prefix}/world/ctl"

    @property
    def world_episode(self) -> str:
        return f"{self.prefix}/world/episode"

    def world_sense(self, drone: str) -> str:
        return f"{self.prefix}/world/sense/{drone}"

    @property
    def world_sense_all(self) -> str:
        return f"{self.prefix}/world/sense/*"

    @property
    def world_report(self) -> str:
        return f"{self.prefix}/world/report"

    def world_alive(self, incarnation: int) -> str:
        return f"{self.prefix}/world/alive/{incarnation}"

    @property
    def world_alive_all(self) -> str:
        return f"{self.prefix}/world/alive/*"

    # -- the learner service (agent/learning_protocol.py) ---------------------------------------

    def learn_transition(self, drone: str) -> str:
        return f"{self.prefix}/learn/transition/{drone}"

    @property
    def learn_transition_all(self) -> str:
        return f"{self.prefix}/learn/transition/*"

    @property
    def learn_weights(self) -> str:
        return f"{self.prefix}/learn/weights"

    @property
    def learn_latest(self) -> str:
        return f"{self.prefix}/learn/latest"

    @property
    def learn_report(self) -> str:
        return f"{self.prefix}/learn/report"

    def learn_alive(self, incarnation: int) -> str:
        return f"{self.prefix}/learn/alive/{incarnation}"

    @property
    def learn_alive_all(self) -> str:
        return f"{self.prefix}/learn/alive/*"

    def parse_alive(self, key: str) -> tuple[str, int] | None:
        """(id, incarnation) of a liveliness key, None for anything else."""
        parts = key.split("/")
        if len(parts) != 5 or parts[:3] != [ROOT, self.swarm, "alive"]:
            return None
        agent, inc = parts[3], parts[4]
        if not _NAME.match(agent) or not inc.isdigit():
            return None
        return agent, int(inc)

    def phase_of(self, key: str) -> str:
        """The phase chunk of an epos key (up/down), or 'other' for metering."""
        parts = key.split("/")
        return parts[-2] if len(parts) == 6 and parts[-2] in PHASES else "other"

    @staticmethod
    def last_chunk(key: str) -> str:
        """Who a key names as its writer (agent/roles.py): its last chunk."""
        return key.rsplit("/", 1)[-1]
