"""``skein ctl``: the operator's command to the swarm (go, pause, resume, abort, release).

Publishes one OperatorCommand on `operator/command` over the authenticated zenoh session
(with the swarm's access control only the operator's and the leader's certificates may
write that key), then waits for the leader's CommandAck: *accepted* (or *refused*, with
the reason) at once, then *applied* once every UAV it concerns reports the order in its
state (or *timed out*). One line is printed for each answer.

The command_id is the Unix time in nanoseconds: it increases from one call to the next,
as the leader requires (a command_id not above the last one it accepted from this
operator is refused as a replay). Until an answer comes, the command is re-sent (with
the same command_id) every `RESEND_S`: a publication made before zenoh has routed the
leader's subscription to this session is otherwise lost.

Exit codes: 0 applied; 1 refused, timed out, or no answer within ``--wait``; 2 a usage
or configuration error (one line on stderr).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

HELP = ("send the operator's command to the swarm's leader (go, pause, resume, abort, "
        "release UAV) and wait for it to be applied")

DEFAULT_SWARM = "skein"
DEFAULT_OPERATOR = "operator"
DEFAULT_WAIT_S = 20.0
RESEND_S = 1.0
EXIT_APPLIED = 0
EXIT_NOT_APPLIED = 1


def add_arguments(p: argparse.ArgumentParser) -> None:
    from comms.messages import ControlAction

    p.add_argument("action", choices=[a.value for a in ControlAction],
                   help="go: start the mission; pause / resume; abort: land or return to "
                        "launch (the scenario's on_abort); release UAV: hand a UAV the "
                        "operator took over back to its agent")
    p.add_argument("uav", nargs="?", default=None, metavar="UAV",
                   help="the one UAV it is for (default: the whole swarm; release needs one)")
    p.add_argument("--zenoh", type=Path, metavar="FILE", required=True,
                   help="zenoh config file with the operator's certificate (mTLS: see "
                        "`skein certs`; `skein swarm` writes OUT/config/zenoh-operator.json5)")
    p.add_argument("--insecure", action="store_true",
                   help="run on a zenoh config that does not authenticate its peers")
    p.add_argument("--swarm", default=DEFAULT_SWARM, metavar="NAME",
                   help=f"swarm name: keys live under skein/NAME/ (default {DEFAULT_SWARM})")
    p.add_argument("--operator-id", default=DEFAULT_OPERATOR, metavar="ID",
                   help=f"the operator id the leader takes commands from (default "
                        f"{DEFAULT_OPERATOR})")
    p.add_argument("--wait", type=float, default=DEFAULT_WAIT_S, metavar="S",
                   help=f"wait at most S seconds for the command to be applied (default "
                        f"{DEFAULT_WAIT_S:g})")


def run(args: argparse.Namespace) -> int:
    import asyncio
    import time

    from agent.cli.authenticated import config_name, require_authenticated
    from comms.config import CommsConfigError, as_config
    from comms.keys import KeyExprError, validate_id
    from comms.messages import AckResult, CommandAck, ControlAction, OperatorCommand
    from comms.session import CommsError, Received, SwarmSession
    from planner.fields import ScenarioError

    action = ControlAction(args.action)
    if action is ControlAction.RELEASE and args.uav is None:
        raise ScenarioError("UAV", "release needs the UAV to hand back")
    if not (args.wait > 0):
        raise ScenarioError("--wait", f"must be > 0, got {args.wait:g}")
    try:
        validate_id(args.swarm, "--swarm")
        validate_id(args.operator_id, "--operator-id")
        if args.uav is not None:
            validate_id(args.uav, "UAV")
        config: Any = as_config(args.zenoh)
        require_authenticated(config, config_name(args.zenoh), "--zenoh",
                              insecure=args.insecure)
    except (CommsConfigError, KeyExprError) as exc:
        raise ScenarioError("--zenoh" if isinstance(exc, CommsConfigError) else "ids",
                            str(exc)) from None

    command = OperatorCommand(operator_id=args.operator_id, command_id=time.time_ns(),
                              action=action, uav_id=args.uav, stamp_ns=time.time_ns())
    what = action.value + ("" if args.uav is None else f" {args.uav}")

    def say(line: str) -> None:
        print(line, flush=True)

    async def main(session: SwarmSession) -> int:
        acks: asyncio.Queue[CommandAck] = asyncio.Queue()

        def on_ack(received: Received) -> None:
            ack = received.message
            if isinstance(ack, CommandAck) and ack.operator_id == command.operator_id and \
                    ack.command_id == command.command_id:
                acks.put_nowait(ack)

        handle = session.subscribe(session.keys.command_ack(), on_ack)
        deadline = time.monotonic() + args.wait
        accepted = False
        answered = False
        next_send = 0.0
        try:
            while True:
                now = time.monotonic()
                if now >= deadline:
                    say(f"no answer: {what} (command {command.command_id}) "
                        + ("not applied" if accepted else "not acknowledged by any leader")
                        + f" within {args.wait:g} s")
                    return EXIT_NOT_APPLIED
                if not answered and now >= next_send:
                    next_send = now + RESEND_S
                    try:
                        session.publish(command)
                    except CommsError as exc:
                        say(f"error: {exc}")
                        return EXIT_NOT_APPLIED
                try:
                    ack = await asyncio.wait_for(acks.get(),
                                                 min(deadline, next_send) - time.monotonic()
                                                 if not answered else deadline - now)
                except TimeoutError:
                    continue
                answered = True
                detail = f": {ack.detail}" if ack.detail else ""
                if ack.result is AckResult.REFUSED:
                    if accepted:
                        continue  # a re-sent copy refused as a replay of the one accepted
                    say(f"refused: {what} (command {ack.command_id}){detail}")
                    return EXIT_NOT_APPLIED
                if ack.result is AckResult.ACCEPTED:
                    accepted = True
                    say(f"accepted: {what} (command {ack.command_id}) by {ack.leader_id}")
                    continue
                uavs = ", ".join(ack.applied_uav_ids) or "none"
                if ack.result is AckResult.APPLIED:
                    say(f"applied: {what} (command {ack.command_id}) by {uavs}")
                    return EXIT_APPLIED
                say(f"timed out: {what} (command {ack.command_id}){detail}; applied by {uavs}")
                return EXIT_NOT_APPLIED
        finally:
            handle.close()

    try:
        session = SwarmSession.open(config, args.swarm)
    except (CommsError, CommsConfigError) as exc:
        raise ScenarioError("--zenoh", str(exc)) from None
    try:
        return asyncio.run(main(session))
    finally:
        session.close()
