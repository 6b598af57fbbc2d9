#!/usr/bin/env python3
"""Write the Zenoh access control (``flipteam router --acl FILE``) for vehicles v1..vN, or for
the vehicle ids given, as JSON on stdout. Only the standard library: it runs anywhere.

    python3 docker/acl.py 1 > docker/acl.json          # vehicle v1 (the file in this folder)
    python3 docker/acl.py 10 > secrets/acl.json        # v1..v10
    python3 docker/acl.py --vehicles v1,alpha > acl.json
    python3 docker/acl.py 3 --person p1 > acl.json   # v1..v3, and one person answering them all

Default deny. One identity (zenoh username) per role and vehicle, which the router's ``--users``
dictionary must hold, and one monitor identity for every vehicle:

- ``arbiter-<v>``: publishes ``flipteam/<v>/{state,decision,alert,episode,diagnostics}``, holds the
  token ``flipteam/<v>/arbiter/alive``, receives ``flipteam/<v>/operator/**``,
  ``flipteam/<v>/autonomy/**``, the person's state ``flipteam/<v>/person`` and the operator's
  liveliness token; and, for a standby arbiter (the same identity, issue 27), holds
  ``.../arbiter/active`` (the lease) and ``.../arbiter/standby``, watches and queries both, and
  receives the active arbiter's ``state``, ``decision`` and ``episode``;
- ``operator-<v>``: publishes ``flipteam/<v>/operator/**`` (intent, setpoint), holds the token
  ``flipteam/<v>/operator/alive``, receives what the arbiter publishes and its token;
- ``autonomy-<v>``: publishes ``flipteam/<v>/autonomy/**`` (the arbiter's ``--autonomy external``),
  receives state and decision;
- ``person-<id>`` (``--person ID``, issue 26: ``flipteam operator --fleet N --people 1``): for every
  vehicle v, what ``operator-<v>`` may, and publishes the person's state ``flipteam/<v>/person``,
  which no one else may; and the fleet's lockstep board (``flipteam arbiter --board N``):
  ``arbiter-<v>`` publishes its request ``flipteam/<v>/request``, which no one else may, subscribes
  to and receives every vehicle's of the fleet, and queries their arbiters' tokens (the start);
- ``monitor`` (health checks, dashboards): subscribes to and queries the liveliness of
  ``flipteam/**``, publishes nothing.

Every identity also learns where the subscribers of its vehicle's subtree are (egress
``declare_subscriber``): a zenoh client only sends a put for which it knows a subscriber, so a put
that its ACL forbids still reaches the router, which drops and counts it. docs/security.md has the
reasoning; tests/system/test_security.py runs the v1 file.
"""

from __future__ import annotations

import argparse
import json
import re
import sys

ARBITER_OUT = ("state", "decision", "alert", "episode", "diagnostics")
FOLLOWED = ("state", "decision", "episode")  # what a standby arbiter follows of the active's
VEHICLE_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")


def _rule(rule_id: str, flow: str, messages: list[str], keys: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys}


def vehicle_rules(v: str) -> tuple[list[dict], list[dict], list[dict]]:
    """``(rules, subjects, policies)`` of one vehicle."""
    root = f"flipteam/{v}"
    arbiter_out = [f"{root}/{c}" for c in ARBITER_OUT]
    rules = [
        _rule(f"{v}-learn-subscribers", "egress", ["declare_subscriber"], [f"{root}/**"]),
        # arbiter
        _rule(f"{v}-arbiter-publish", "ingress", ["put"], arbiter_out),
        _rule(f"{v}-arbiter-token", "ingress", ["liveliness_token"], [f"{root}/arbiter/alive"]),
        _rule(f"{v}-arbiter-subscribe", "ingress", ["declare_subscriber"],
              [f"{root}/operator/**", f"{root}/autonomy/**", f"{root}/person"]),
        _rule(f"{v}-arbiter-watch-operator", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
              [f"{root}/operator/alive"]),
        _rule(f"{v}-arbiter-receive", "egress", ["put"], [f"{root}/operator/**", f"{root}/autonomy/**",
                                                            f"{root}/person"]),
        _rule(f"{v}-operator-token-to-arbiter", "egress", ["liveliness_token"], [f"{root}/operator/alive"]),
        # the standby arbiter (issue 27): the lease and its own token, the active arbiter's stream followed
        _rule(f"{v}-arbiter-lease", "ingress", ["liveliness_token"], [f"{root}/arbiter/active", f"{root}/arbiter/standby"]),
        _rule(f"{v}-arbiter-follow", "ingress", ["declare_subscriber"], [f"{root}/{c}" for c in FOLLOWED]),
        # the active watches the standby's token too: it steps back after a silence only with a
        # standby there to fly on (the hung active's rule, core/standby.py)
        _rule(f"{v}-arbiter-watch-lease", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
              [f"{root}/arbiter/active", f"{root}/arbiter/standby"]),
        _rule(f"{v}-arbiter-followed", "egress", ["put"], [f"{root}/{c}" for c in FOLLOWED]),
        _rule(f"{v}-lease-to-arbiter", "egress", ["liveliness_token"], [f"{root}/arbiter/active",
                                                                          f"{root}/arbiter/standby"]),
        # operator
        _rule(f"{v}-operator-publish", "ingress", ["put"], [f"{root}/operator/**"]),
        _rule(f"{v}-operator-token", "ingress", ["liveliness_token"], [f"{root}/operator/alive"]),
        _rule(f"{v}-operator-subscribe", "ingress", ["declare_subscriber"], arbiter_out),
        _rule(f"{v}-operator-watch-arbiter", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
              [f"{root}/arbiter/alive"]),
        _rule(f"{v}-operator-receive", "egress", ["put"], arbiter_out),
        _rule(f"{v}-arbiter-token-to-operator", "egress", ["liveliness_token"], [f"{root}/arbiter/alive"]),
        # external autonomy
        _rule(f"{v}-autonomy-publish", "ingress", ["put"], [f"{root}/autonomy/**"]),
        _rule(f"{v}-autonomy-subscribe", "ingress", ["declare_subscriber"], [f"{root}/state", f"{root}/decision"]),
        _rule(f"{v}-autonomy-receive", "egress", ["put"], [f"{root}/state", f"{root}/decision"]),
    ]
    subjects = [{"id": f"{role}-{v}", "usernames": [f"{role}-{v}"]} for role in ("arbiter", "operator", "autonomy")]
    policies = [
        {"id": f"arbiter-{v}", "subjects": [f"arbiter-{v}"],
         "rules": [f"{v}-learn-subscribers", f"{v}-arbiter-publish", f"{v}-arbiter-token", f"{v}-arbiter-subscribe",
                   f"{v}-arbiter-watch-operator", f"{v}-arbiter-receive", f"{v}-operator-token-to-arbiter",
                   f"{v}-arbiter-lease", f"{v}-arbiter-follow", f"{v}-arbiter-watch-lease", f"{v}-arbiter-followed",
                   f"{v}-lease-to-arbiter"]},
        {"id": f"operator-{v}", "subjects": [f"operator-{v}"],
         "rules": [f"{v}-learn-subscribers", f"{v}-operator-publish", f"{v}-operator-token",
                   f"{v}-operator-subscribe", f"{v}-operator-watch-arbiter", f"{v}-operator-receive",
                   f"{v}-arbiter-token-to-operator"]},
        {"id": f"autonomy-{v}", "subjects": [f"autonomy-{v}"],
         "rules": [f"{v}-learn-subscribers", f"{v}-autonomy-publish", f"{v}-autonomy-subscribe",
                   f"{v}-autonomy-receive"]},
    ]
    return rules, subjects, policies


def person_rules(person: str, vehicles: list[str]) -> tuple[list[dict], dict, dict]:
    """``(rules, subject, policy)`` of the person ``person`` answering ``vehicles``: the operator's
    rights on each (its rules, by their ids), and the person's state ``flipteam/<v>/person``."""
    roots = [f"flipteam/{v}" for v in vehicles]
    rules = [_rule(f"{person}-person-publish", "ingress", ["put"],
                   [k for r in roots for k in (f"{r}/operator/**", f"{r}/person")])]
    shared = [f"{v}-{r}" for v in vehicles for r in ("learn-subscribers", "operator-token", "operator-subscribe",
                                                      "operator-watch-arbiter", "operator-receive",
                                                      "arbiter-token-to-operator")]
    subject = {"id": f"person-{person}", "usernames": [f"person-{person}"]}
    policy = {"id": f"person-{person}", "subjects": [f"person-{person}"], "rules": [f"{person}-person-publish", *shared]}
    return rules, subject, policy


def board_rules(vehicles: list[str]) -> tuple[list[dict], dict[str, list[str]]]:
    """``(rules, by arbiter policy id: its rule ids)`` of the fleet's lockstep board: each arbiter
    publishes its own vehicle's request and reads every vehicle's."""
    keys, alive = [f"flipteam/{v}/request" for v in vehicles], [f"flipteam/{v}/arbiter/alive" for v in vehicles]
    rules = [_rule("board-subscribe", "ingress", ["declare_subscriber"], keys),
             _rule("board-receive", "egress", ["put", "declare_subscriber"], keys),
             # at the start each arbiter waits for every other's token (after its subscriptions)
             _rule("board-watch-arbiters", "ingress", ["liveliness_query"], alive),
             _rule("board-arbiter-tokens", "egress", ["liveliness_token"], alive)]
    rules += [_rule(f"{v}-arbiter-board-publish", "ingress", ["put"], [f"flipteam/{v}/request"]) for v in vehicles]
    return rules, {f"arbiter-{v}": [f"{v}-arbiter-board-publish", "board-subscribe", "board-receive",
                                    "board-watch-arbiters", "board-arbiter-tokens"] for v in vehicles}


def access_control(vehicles: list[str], person: str | None = None) -> dict:
    """zenoh's ``access_control`` object for these vehicles (default deny), and ``person``'s if given."""
    rules = [
        _rule("monitor-subscribe", "ingress", ["declare_subscriber", "declare_liveliness_subscriber",
                                               "liveliness_query"], ["flipteam/**"]),
        _rule("monitor-receive", "egress", ["put", "declare_subscriber", "liveliness_token"], ["flipteam/**"]),
    ]
    subjects = [{"id": "monitor", "usernames": ["monitor"]}]
    policies = [{"id": "monitor", "subjects": ["monitor"], "rules": ["monitor-subscribe", "monitor-receive"]}]
    for v in vehicles:
        r, s, p = vehicle_rules(v)
        rules += r
        subjects += s
        policies += p
    if person is not None:
        r, s, p = person_rules(person, vehicles)
        rules += r
        subjects.append(s)
        policies.append(p)
        r, extra = board_rules(vehicles)
        rules += r
        for p in policies:
            p["rules"] += extra.get(p["id"], [])
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="acl.py", description="Write the Zenoh ACL (JSON) for flipteam vehicles.")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("n", nargs="?", type=int, help="vehicles v1..vN")
    g.add_argument("--vehicles", help="comma-separated vehicle ids")
    ap.add_argument("--person", metavar="ID", help="a person answering all these vehicles: identity person-ID")
    args = ap.parse_args(argv)
    if args.vehicles is not None:
        vehicles = [v.strip() for v in args.vehicles.split(",") if v.strip()]
    else:
        if args.n < 1:
            ap.error("N must be >= 1")
        vehicles = [f"v{k}" for k in range(1, args.n + 1)]
    bad = [v for v in vehicles if not VEHICLE_RE.fullmatch(v)]
    if bad or not vehicles:
        ap.error(f"bad vehicle id(s): {bad}; expected [A-Za-z0-9_-]{{1,64}}")
    if args.person is not None and not VEHICLE_RE.fullmatch(args.person):
        ap.error(f"bad person id {args.person!r}; expected [A-Za-z0-9_-]{{1,64}}")
    json.dump(access_control(vehicles, args.person), sys.stdout, indent=1)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
