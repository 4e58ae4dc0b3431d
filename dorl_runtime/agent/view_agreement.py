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
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dorl_runtime.agent.envelope import Envelope, EnvelopeRejected, Kind, pack_map, unpack_map
from dorl_runtime.agent.membership import View
from dorl_runtime.agent.runs import RunState
from dorl_runtime.epos.messages import MembershipChanged

if TYPE_CHECKING:
    from dorl_runtime.agent.runtime import AgentRuntime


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
        elif body["op"] == "resume":
            members = body.get("members")
            if not isinstance(members, list) or not all(isinstance(m, int) for m in members):
                raise EnvelopeRejected("bad-body", "resume without members")
            self._on_resume(st, sender, env.epoch, tuple(members), body["iteration"])
        else:
            raise EnvelopeRejected("bad-body", f"view op {body['op'][:20]!r}")

    def _on_probe(self, st: RunState, sender: int, epoch: int, view: str) -> None:
        rt = self.rt
        if epoch > st.view.epoch:  # this agent has not seen the departure yet: it will SYNC itself
            rt.hold(Envelope(rt.keys.swarm, Kind.VIEW, str(sender), 0, st.run, epoch, view, 0,
                             pack_map({"op": "probe", "iteration": 0})))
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
        now = rt.clock()
        rt.report({"ev": "resume", "run": st.run, "epoch": epoch, "iteration": iteration,
                   "members": len(members), "detected": st.detect_wall or now, "t": now,
                   "redone": st.redone, "plan": st.core.selected if st.core is not None else -1})
        if st.core is not None:
            rt.runs.apply(st, st.core.handle(MembershipChanged(epoch, members, iteration, now, warm=st.warm)))
        rt.replay()

    def _send(self, st: RunState, to: int, iteration: int, body: bytes) -> None:
        self.rt.put_env(Kind.VIEW, to, "view", st.run, st.view.epoch, st.view.digest, iteration, body)
