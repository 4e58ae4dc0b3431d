"""View agreement: how the survivors of a run agree on a new view after members leave.

When a member of the running view leaves, every survivor computes the same new view — the run's
members minus the departed, epoch = how many have left — and sends the new view's root a SYNC
with the iteration its core is at. The root waits for every survivor, then sends RESUME with
the smallest of those iterations (so nobody skips one), and every core gets
`MembershipChanged(epoch, members, iteration)`. A RESUME that arrives before this agent noticed
the departure itself is accepted when its members are a subset of the current view. SYNCs are
resent until RESUME arrives; a duplicate SYNC after RESUME gets RESUME again. A survivor set
without a strict majority of the run's members does not resume: an agent cut off from the
router sees everybody leave and must not carry on alone.

Epochs are `AgentRuntime.epoch_of(members)`: one member set, one epoch. So an agent that started
the run after a departure (it is *fresh* in the view) and one that started before and repaired
into it meet in the same view, and the SYNC/RESUME exchange reconciles them: no iteration of that
view can have completed without the repairer, so a fresh root answers a SYNC at once with RESUME
at its own iteration; a root that repaired waits for every member, and a member that never saw
the departure (it started fresh) sends no SYNC, so the root's SYNC resend asks the members it
lacks (`probe`) and a fresh member answers with its iteration.

Healing. A departure seen in liveliness may be the observer's own lapse: an agent whose link
lapsed (frozen, starved, a stalled router) sees everybody leave and is isolated, while the others
may have seen it leave, or not (a stalled router: all of them are cut off at once). Left there,
it would refuse every message of the view the others still run in, for good. So an isolated
agent whose peers come back in the lifetime they started the run in (the same incarnation: a
restarted process never comes back into a run) re-forms its view from the view its core is in
(`RunState.resumed_view`) and those peers, once they are a majority again: the core's own view
when all are back (nothing to agree), or a smaller one agreed by SYNC/RESUME as after any
departure. The others' tokens come back as each reconnects, spread over seconds, so it heals at
once when all are back, else `HEAL_WAIT_S` after the last one came, and widens a re-formed view
that has not resumed yet when one more comes back. Then it asks the members of its view where they are
(`ask`); a member in a smaller view that includes it answers with that view (`view`), and so
does any member whose message of a newer view it holds: the asker checks the answer against the
view's digest and epoch, takes it if it is a subset of its own view with a majority, and SYNCs
its root (an answer that leaves out a member alive here is taken only once it was repeated
`OFFERS_BEFORE_TAKING` times: liveliness may just not have agreed yet). Views only shrink this
way, so the exchange ends, and every agent ends in one view.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dorl_runtime.agent.envelope import Envelope, EnvelopeRejected, Kind, pack_map, unpack_map
from dorl_runtime.agent.membership import View, digest
from dorl_runtime.agent.runs import RunState
from dorl_runtime.epos.messages import MembershipChanged

if TYPE_CHECKING:
    from dorl_runtime.agent.runtime import AgentRuntime


# Answers naming a view that leaves out members alive here, before this agent takes it anyway
OFFERS_BEFORE_TAKING = 3
# How long a cut-off agent waits, after the last token came back, for the rest before it re-forms
# a view without them. The others reconnect on Zenoh's retry schedule (every 1 s, backing off to
# 4 s), so after a stalled router their tokens come back spread over seconds: a shorter wait had
# a re-formed view leave out a member that came back a moment later (measured: 1 stall in 3).
HEAL_WAIT_S = 4.0


def root_of(members: tuple[int, ...]) -> int:
    return max(members)  # the tree puts the highest id at position 0


class ViewAgreement:
    """The SYNC/RESUME exchange of one agent; the state it keeps is the run's (`RunState`)."""

    def __init__(self, runtime: AgentRuntime) -> None:
        self.rt = runtime

    def on_departure(self, st: RunState) -> None:
        """A member of the running view has left liveliness."""
        rt = self.rt
        alive = {int(m) for m in rt.membership.members if m.isdigit()}
        survivors = tuple(m for m in st.view.members if m in alive or m == rt.id)
        if survivors == st.view.members:
            return
        if st.detect_wall is None or st.resumed_epoch == st.view.epoch:
            st.detect_wall = rt.clock()
        epoch = rt.epoch_of(survivors)
        gone = sorted(set(st.view.members) - set(survivors))
        st.view = View(st.run, epoch, survivors)
        st.syncs = {}
        if 2 * len(survivors) <= len(st.start_members):
            # Without a majority this agent may be the one cut off: do not carry on alone.
            st.isolated = True
            rt.report({"ev": "isolated", "run": st.run, "members": len(survivors)})
            if rt.on_out_of_step is not None:
                rt.on_out_of_step("isolated", st.run)
            return
        rt.report({"ev": "detect", "run": st.run, "epoch": epoch, "members": len(survivors),
                   "digest": st.view.digest, "gone": gone, "t": rt.clock()})
        self._send_sync(st)
        rt.replay()

    def on_sync_timer(self, st: RunState, epoch: int) -> None:
        """Resend the SYNC of `epoch` while that view has not resumed."""
        if st.view.epoch == epoch and st.resumed_epoch < epoch and not st.isolated:
            self._send_sync(st)
            if root_of(st.view.members) == self.rt.id:
                self._probe(st)

    def _probe(self, st: RunState) -> None:
        """As the root of a view not yet resumed: ask the members whose SYNC has not come (they may
        have started the run in this view and never seen a departure)."""
        body = pack_map({"op": "probe", "iteration": 0})
        for m in st.view.members:
            if m != self.rt.id and m not in st.syncs:
                self._send(st, m, 0, body)

    def on_message(self, st: RunState, env: Envelope) -> None:
        body = unpack_map(env.body, {"op": str, "iteration": int})
        sender = int(env.sender)
        if body["op"] == "sync":
            self._on_sync(st, sender, env.epoch, env.view, body["iteration"])
        elif body["op"] == "probe":
            self._on_probe(st, sender, env.epoch, env.view)
        elif body["op"] in ("resume", "view"):
            members = body.get("members")
            if not isinstance(members, list) or not all(type(m) is int for m in members):
                raise EnvelopeRejected("bad-body", f"{body['op']} without members")
            if body["op"] == "resume":
                self._on_resume(st, sender, env.epoch, tuple(members), body["iteration"])
            else:
                self._on_view(st, sender, env.epoch, env.view, tuple(sorted(set(members))))
        elif body["op"] == "ask":
            self._on_ask(st, sender, env.epoch, env.view)
        else:
            raise EnvelopeRejected("bad-body", f"view op {body['op'][:20]!r}")

    def _on_probe(self, st: RunState, sender: int, epoch: int, view: str) -> None:
        rt = self.rt
        if epoch > st.view.epoch:  # this agent has not seen the departure yet: it will SYNC itself
            rt.hold(Envelope(rt.keys.swarm, Kind.VIEW, str(sender), 0, st.run, epoch, view, 0,
                             pack_map({"op": "probe", "iteration": 0})))
            self.ask(st, sender)  # ... unless it never will (its departure was a lapse): ask
            return
        if epoch != st.view.epoch or view != st.view.digest:
            raise EnvelopeRejected("other-view", f"probe epoch {epoch} view {view}")
        if sender != root_of(st.view.members):
            raise EnvelopeRejected("not-root", f"probe from {sender}")
        if st.resumed_epoch == epoch:  # running in this view (started in it): say where
            iteration = st.core.iteration if st.core is not None else 0
            self._send(st, sender, iteration, pack_map({"op": "sync", "iteration": iteration}))

    def _send_sync(self, st: RunState) -> None:
        rt = self.rt
        root = root_of(st.view.members)
        iteration = st.core.iteration if st.core is not None else 0
        if root == rt.id:
            self._on_sync(st, rt.id, st.view.epoch, st.view.digest, iteration)
        else:
            self._send(st, root, iteration, pack_map({"op": "sync", "iteration": iteration}))
        rt.set_timer(("sync", st.run, st.view.epoch), rt.sync_resend_s)

    def _on_sync(self, st: RunState, sender: int, epoch: int, view: str, iteration: int) -> None:
        rt = self.rt
        if epoch in st.resume_sent and sender != rt.id:
            # The member missed our RESUME: send it again.
            rt.put_env(Kind.VIEW, sender, "view", st.run, epoch, view, iteration, st.resume_sent[epoch])
            return
        if epoch != st.view.epoch or view != st.view.digest:
            if epoch > st.view.epoch:
                # The sender noticed the departure first: keep its SYNC until this agent does.
                rt.hold(Envelope(rt.keys.swarm, Kind.VIEW, str(sender), 0, st.run, epoch, view,
                                 iteration, pack_map({"op": "sync", "iteration": iteration})))
                self.ask(st, sender)
                return
            raise EnvelopeRejected("other-view", f"sync epoch {epoch} view {view}")
        if root_of(st.view.members) != rt.id:
            raise EnvelopeRejected("not-root", f"sync to {rt.id}")
        if sender not in st.view.members:
            raise EnvelopeRejected("not-member", str(sender))
        if st.fresh and sender != rt.id:
            # a member repairs into the view this root started in: nothing of it ran without that member
            resume = st.core.iteration if st.core is not None else 0
            st.resume_sent[epoch] = pack_map({"op": "resume", "iteration": resume, "members": list(st.view.members)})
            rt.put_env(Kind.VIEW, sender, "view", st.run, epoch, view, resume, st.resume_sent[epoch])
            return
        st.syncs[sender] = iteration
        if set(st.syncs) == set(st.view.members):
            resume = min(st.syncs.values())
            st.redone = max(st.syncs.values()) - resume
            body = pack_map({"op": "resume", "iteration": resume, "members": list(st.view.members)})
            st.resume_sent[st.view.epoch] = body
            for m in st.view.members:
                if m != rt.id:
                    self._send(st, m, resume, body)
            self._resume(st, st.view.epoch, st.view.members, resume)

    def _on_resume(self, st: RunState, sender: int, epoch: int, members: tuple[int, ...], iteration: int) -> None:
        if epoch <= st.resumed_epoch:
            return  # a repeated RESUME
        if not set(members) <= set(st.view.members) or self.rt.id not in members:
            raise EnvelopeRejected("other-view", f"resume for {len(members)} members")
        if sender != root_of(members) or epoch != self.rt.epoch_of(members):
            raise EnvelopeRejected("bad-resume", f"from {sender} epoch {epoch}")
        st.view = View(st.run, epoch, tuple(sorted(members)))
        st.isolated = False
        self._resume(st, epoch, st.view.members, iteration)

    def _resume(self, st: RunState, epoch: int, members: tuple[int, ...], iteration: int) -> None:
        rt = self.rt
        st.resumed_epoch = epoch
        st.resumed_view = st.view
        st.healing = False
        now = rt.clock()
        rt.report({"ev": "resume", "run": st.run, "epoch": epoch, "iteration": iteration,
                   "members": len(members), "detected": st.detect_wall or now, "t": now,
                   "redone": st.redone, "plan": st.core.selected if st.core is not None else -1})
        if st.core is not None:
            rt.runs.apply(st, st.core.handle(MembershipChanged(epoch, members, iteration, now, warm=st.warm)))
        rt.replay()

    def _send(self, st: RunState, to: int, iteration: int, body: bytes) -> None:
        self.rt.put_env(Kind.VIEW, to, "view", st.run, st.view.epoch, st.view.digest, iteration, body)

    # --- healing (module docstring): a cut-off agent whose peers come back ---------------------

    def _as_started(self, st: RunState, m: int) -> bool:
        """Member `m` is alive now in the lifetime it started the run in."""
        return m == self.rt.id or self.rt.membership.incarnation(str(m)) == st.incarnations.get(m)

    def _returned(self, st: RunState) -> tuple[int, ...]:
        """The members of the core's view alive now in the lifetime they started the run in."""
        return tuple(m for m in st.resumed_view.members if self._as_started(st, m))

    def on_return(self, st: RunState, agent: int) -> None:
        """`agent`'s liveliness token is back (or newer): heal if this agent was cut off."""
        if not (st.isolated or st.healing) or agent not in st.resumed_view.members:
            return
        back = self._returned(st)
        if agent not in back:
            return  # another lifetime: it takes part from the next run
        if back == st.resumed_view.members or (st.healing and set(back) > set(st.view.members)):
            self._heal(st)
        elif st.isolated:
            self.rt.set_timer(("heal", st.run, 0), HEAL_WAIT_S)  # after the others' reconnections

    def on_heal_timer(self, st: RunState) -> None:
        if st.isolated:
            self._heal(st)

    def _heal(self, st: RunState) -> None:
        rt = self.rt
        back = self._returned(st)
        if 2 * len(back) <= len(st.start_members):
            return  # still cut off from a majority
        rt.cancel_timer(("heal", st.run, 0))
        st.isolated = False
        st.syncs = {}
        if back == st.resumed_view.members:  # the core never left this view: nothing to agree
            st.view, st.healing = st.resumed_view, False
        else:
            st.view, st.healing = View(st.run, rt.epoch_of(back), back), True
        rt.report({"ev": "healed", "run": st.run, "epoch": st.view.epoch, "members": len(back),
                   "digest": st.view.digest, "t": rt.clock()})
        if st.healing:
            self._send_sync(st)
        for m in st.view.members:  # some may have gone on in a smaller view with this agent in it
            if m != rt.id:
                self.ask(st, m)
        rt.replay()

    def ask(self, st: RunState, member: int, *, again: bool = False) -> None:
        """Ask a member of this agent's view for its view (at most once per resend interval, but
        `again` when a timer says so)."""
        rt = self.rt
        if member == rt.id or member not in st.view.members or st.isolated:
            return
        now = rt.clock()
        key = (member, st.view.epoch)
        if not again and now - st.asked.get(key, float("-inf")) < rt.sync_resend_s:
            return
        st.asked[key] = now
        self._send(st, member, 0, pack_map({"op": "ask", "iteration": 0}))

    def _on_ask(self, st: RunState, sender: int, epoch: int, view: str) -> None:
        """A member behind this agent's view (an older epoch) asks where it is: say, if it is in it."""
        if epoch >= st.view.epoch or sender not in st.view.members or st.isolated:
            return
        self._send(st, sender, 0, pack_map({"op": "view", "iteration": 0, "members": list(st.view.members)}))

    def _on_view(self, st: RunState, sender: int, epoch: int, view: str, members: tuple[int, ...]) -> None:
        """A member's answer: its view, newer than this agent's. Taken when it checks out and is a
        subset of this agent's view with a majority, then agreed as after a departure."""
        rt = self.rt
        if epoch <= st.view.epoch or st.isolated:
            return  # not newer than where this agent is (answers cross; the first one moved it)
        if digest(members) != view or epoch != rt.epoch_of(members):
            raise EnvelopeRejected("bad-view", f"members do not make view {view[:12]} at epoch {epoch}")
        if rt.id not in members or sender not in members or not set(members) <= set(st.view.members):
            raise EnvelopeRejected("other-view", f"view of {len(members)} members from {sender}")
        if 2 * len(members) <= len(st.start_members):
            return
        gone = sorted(set(st.view.members) - set(members))
        if any(self._as_started(st, m) for m in gone):
            # Someone it leaves out is alive here: the other side may not have seen that yet (a
            # token back late); give liveliness a few answers' time to agree before taking it.
            st.offers[view] = st.offers.get(view, 0) + 1
            if st.offers[view] < OFFERS_BEFORE_TAKING:
                rt.set_timer(("ask", st.run, sender), rt.sync_resend_s)  # ask again: it may change
                return
        if st.detect_wall is None or st.resumed_epoch == st.view.epoch:
            st.detect_wall = rt.clock()
        st.view = View(st.run, epoch, members)
        st.syncs = {}
        st.healing = False
        rt.report({"ev": "detect", "run": st.run, "epoch": epoch, "members": len(members),
                   "digest": st.view.digest, "gone": gone, "t": rt.clock(), "by": sender})
        self._send_sync(st)
        rt.replay()
