"""Who may say what in a swarm: one Zenoh user per role, and the router's access control.

A shared password lets whoever holds it do everything: stop every agent, command runs, report
for any agent, declare any liveliness token. So a swarm started by `dorl swarm up|fly|train`
gives every process a user of its own — `agent-<id>`, `world`, `learner`, `orchestrator` — with
a password derived from the swarm's secret (`role_password`: HMAC-SHA256 of the swarm name and
the user), and the router refuses, per user and per key expression, anything that user's role
does not do (Zenoh 1.x `access_control`, default deny):

    role           may put / declare                                  on (under dorl/<swarm>/)
    agent-<k>      put                                                epos/*/*/<k>, share/<k>, report/<k>,
                                                                      learn/transition/<k>
                   liveliness token                                   alive/<k>/*
                   query                                              world/sense/<k>, learn/latest
                   subscribe                                          epos/<k>/**, share/*, ctl,
                                                                      world/episode, learn/weights
    world          put world/episode, world/report; token world/alive/*; queryable and replies on
                   world/sense/*; subscribe world/ctl
    learner        put learn/weights, learn/report; token learn/alive/*; queryable and replies on
                   learn/latest; subscribe learn/transition/*, world/report
    orchestrator   put ctl, world/ctl; subscribe and query anything; no tokens, no replies
    router-<name>  everything (another site's router relays its own clients, whom it checks)

Every role may subscribe to liveliness and query it, and receives whatever the router routes to
it. Because every key a process writes names its writer last (agent/keys.py), an agent can speak
only as itself; the receivers check that the envelope's sender is the key's. A user in the
router's dictionary whose name is no role is the operator's (the credentials given to `dorl
swarm up`, which `dorl swarm run` uses again): it has the orchestrator's rights.

An agent process gets only its own password, never the secret, so holding one agent's password
lets a peer be that agent and nothing more.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import re
from collections.abc import Iterable
from pathlib import Path

from dorl_runtime.agent.keys import ROOT, check_name
from dorl_runtime.agent.zconf import Credentials

AGENT_PREFIX = "agent-"
WORLD = "world"
LEARNER = "learner"
ORCHESTRATOR = "orchestrator"
ROUTER_PREFIX = "router-"
_AGENT_USER = re.compile(r"^agent-(\d{1,9})$")

# The message kinds of Zenoh 1.x access control.
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


def agent_user(agent: int) -> str:
    return f"{AGENT_PREFIX}{agent}"


def role_of(user: str) -> str:
    """'agent', 'world', 'learner', 'orchestrator' or 'router' for a user name; any other name is
    the operator's, with the orchestrator's rights."""
    if _AGENT_USER.match(user):
        return "agent"
    if user in (WORLD, LEARNER, ORCHESTRATOR):
        return user
    if user.startswith(ROUTER_PREFIX):
        return "router"
    return ORCHESTRATOR


def role_password(secret: str, swarm: str, user: str) -> str:
    """A role's password: who knows the secret can derive it, who knows it cannot go back."""
    mac = hmac.new(secret.encode(), f"dorl-role/{swarm}/{user}".encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(mac[:24]).decode()


def role_credentials(secret: Credentials, swarm: str, user: str) -> Credentials:
    """The credentials of role `user` in a swarm whose secret is `secret`'s password."""
    return Credentials(user, role_password(secret.password, swarm, user))


def swarm_users(agents: Iterable[int], routers: Iterable[str] = ()) -> list[str]:
    """The users of a swarm's processes: every agent, the world, the learner, the orchestrator
    and the routers of other sites."""
    return [*(agent_user(a) for a in sorted(set(agents))), WORLD, LEARNER, ORCHESTRATOR,
            *(f"{ROUTER_PREFIX}{r}" for r in routers)]


def write_dictionary(path: Path, secret: Credentials, swarm: str, users: Iterable[str]) -> Path:
    """The router's dictionary: every role's derived password, plus the operator's own pair (the
    secret), readable by the owner only."""
    lines = [f"{u}:{role_password(secret.password, swarm, u)}" for u in users]
    if secret.user not in users:
        lines.append(f"{secret.user}:{secret.password}")
    path.touch(mode=0o600)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def dictionary_users(path: str | Path) -> list[str]:
    """The user names of a router's dictionary file (`user:password` lines); ValueError naming
    the line when one is not of that form."""
    users = []
    for n, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ValueError(f"{path}:{n}: expected user:password")
        users.append(user)
    return users


def _rule(rule_id: str, messages: Iterable[str], keys: Iterable[str], flows=("ingress",)) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": list(flows), "messages": list(messages),
            "key_exprs": list(keys)}


def access_control(swarm: str, users: Iterable[str], trusted_interfaces: Iterable[str] = ()) -> dict:
    """The router's `access_control` section for a swarm whose processes log in as `users`.
    Links on a `trusted_interfaces` network interface get a router's rights: the link a site's
    router opened to another site's carries no user of its own dictionary."""
    check_name("swarm name", swarm)
    p = f"{ROOT}/{swarm}"
    users = list(dict.fromkeys(users))
    rules = [
        # what the router may hand to anyone: only what they subscribed to or asked for
        _rule("egress", ALL_MESSAGES, [f"{p}/**"], flows=("egress",)),
        _rule("liveliness", ("declare_liveliness_subscriber", "liveliness_query"), [f"{p}/**"]),
        _rule("world", ("put", "delete"), [f"{p}/world/episode", f"{p}/world/report"]),
        _rule("world-token", ("liveliness_token",), [f"{p}/world/alive/*"]),
        _rule("world-serve", ("declare_queryable", "reply"), [f"{p}/world/sense/*"]),
        _rule("world-listen", ("declare_subscriber",), [f"{p}/world/ctl"]),
        _rule("learner", ("put", "delete"), [f"{p}/learn/weights", f"{p}/learn/report"]),
        _rule("learner-token", ("liveliness_token",), [f"{p}/learn/alive/*"]),
        _rule("learner-serve", ("declare_queryable", "reply"), [f"{p}/learn/latest"]),
        _rule("learner-listen", ("declare_subscriber",), [f"{p}/learn/transition/*", f"{p}/world/report"]),
        _rule("orchestrator", ("put", "delete"), [f"{p}/ctl", f"{p}/world/ctl"]),
        _rule("orchestrator-read", ("declare_subscriber", "query"), [f"{p}/**"]),
        _rule("router", ALL_MESSAGES, [f"{p}/**"], flows=("ingress", "egress")),
        _rule("agent-listen", ("declare_subscriber",), [f"{p}/share/*", f"{p}/ctl", f"{p}/world/episode",
                                                        f"{p}/learn/weights"]),
        _rule("agent-ask", ("query",), [f"{p}/learn/latest"]),
    ]
    by_role: dict[str, list[str]] = {"world": [], "learner": [], "orchestrator": [], "router": []}
    policies = []
    subjects = []
    for user in users:
        role = role_of(user)
        if role != "agent":
            by_role[role].append(user)
            continue
        k = _AGENT_USER.match(user).group(1)
        rules += [
            _rule(f"{user}-put", ("put", "delete"), [f"{p}/epos/*/*/{k}", f"{p}/share/{k}", f"{p}/report/{k}",
                                                     f"{p}/learn/transition/{k}"]),
            _rule(f"{user}-token", ("liveliness_token",), [f"{p}/alive/{k}/*"]),
            _rule(f"{user}-ask", ("query",), [f"{p}/world/sense/{k}"]),
            _rule(f"{user}-listen", ("declare_subscriber",), [f"{p}/epos/{k}/**"]),
        ]
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"rules": ["egress", "liveliness", "agent-listen", "agent-ask",
                                   f"{user}-put", f"{user}-token", f"{user}-ask", f"{user}-listen"],
                         "subjects": [user]})
    role_rules = {
        "world": ["world", "world-token", "world-serve", "world-listen"],
        "learner": ["learner", "learner-token", "learner-serve", "learner-listen"],
        "orchestrator": ["orchestrator", "orchestrator-read"],
        "router": ["router"],
    }
    for role, members in by_role.items():
        if members:
            subjects.append({"id": f"role-{role}", "usernames": members})
            policies.append({"rules": ["egress", "liveliness", *role_rules[role]], "subjects": [f"role-{role}"]})
    trusted = list(dict.fromkeys(trusted_interfaces))
    if trusted:
        subjects.append({"id": "trusted-links", "interfaces": trusted})
        policies.append({"rules": ["router"], "subjects": ["trusted-links"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
