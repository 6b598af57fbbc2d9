"""bench.fleet's layouts and sizing (issue 27 section 2): ``--layouts`` parsing and its one-line
refusals, the sizing arithmetic for 10,000 vehicles (each count worked by hand below), the
figures it takes, the medians and ratios it takes them from, and the TCP traffic count
(bench/common.py's ``tcp_traffic``) on a real loopback connection."""

from __future__ import annotations

import math
import socket

import pytest

from bench import fleet
from bench.common import tcp_traffic
from bench.fleet import Assume, Measured, main, measured_of, parse_figures, parse_layouts, ratio_text, sizing

# worked by hand with the defaults (2 cores, headroom 0.7, loop budget 0.5 cores, a router 1 core,
# 1000 Mbit/s links, 1000 sessions a router, one operator session a vehicle)
FIGURES = Measured(arbiter_ms=4.0, loop_ms=2.5, router_ms=1.0, mavlink_datagrams=60.0, mavlink_bytes=7000.0,
                   zenoh_bytes=10000.0, zenoh_segments=100.0)


def test_layouts_parse():
    assert parse_layouts("1x200,2x100") == [(1, 200), (2, 100)]
    assert parse_layouts(" 1X20 , 4x5") == [(1, 20), (4, 5)]


@pytest.mark.parametrize("text", ["2y100", "0x10", "2x0", "2x", "x5", "1.5x2", "", "2x100,2x100", "-1x5", "2x10x1"])
def test_bad_layout_is_refused_in_one_line(text, capsys):
    with pytest.raises(ValueError):
        parse_layouts(text)
    assert main([f"--layouts={text}"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.count("\n") == 1 and err.startswith(f"bench.fleet: --layouts {text}"), err


def test_layouts_replace_vehicles_and_arbiters(capsys):
    for extra in (["--vehicles", "20"], ["--arbiters", "2"]):
        assert main(["--layouts", "1x20,2x10", *extra]) == 2
        out, err = capsys.readouterr()
        assert out == "" and err.count("\n") == 1 and "--layouts replaces" in err


@pytest.mark.parametrize("argv", [["--starts", "sideways"], ["--steal", "lots"], ["--steal", "0.99"],
                                  ["--repeat", "0"], ["--vehicles", "ten"], ["--vehicles", "1", "--arbiters", "2"]])
def test_other_bad_flags_are_refused_in_one_line(argv, capsys):
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith(f"bench.fleet: {argv[-2]}"), err


def test_sizing_by_hand():
    s = sizing(10000, FIGURES)
    limits = dict(s["limits"])
    assert limits["an arbiter process's loop thread"] == pytest.approx(500 / 2.5)  # 200
    assert limits["a host's cores (arbiters)"] == pytest.approx(2 * 0.7 * 1000 / 4)  # 350
    assert limits["a router's CPU"] == pytest.approx(0.7 * 1000 / 1)  # 700
    assert limits["a router's sessions"] == pytest.approx(1000 / (1 + 1 / 200))  # 995.02
    link = 1e9 / 8 * 0.7  # bytes per second a link is planned for
    assert limits["a network link at an arbiter host (MAVLink)"] == pytest.approx(link / (7000 + 28 * 60))
    assert limits["a network link at a router (Zenoh)"] == pytest.approx(link / (10000 + 52 * 100))
    assert [v for _, v in s["limits"]] == sorted(v for _, v in s["limits"])
    assert s["bottleneck"] == "an arbiter process's loop thread"
    assert s["per_process"] == 200 and s["processes"] == 50
    assert s["arbiter_cores"] == pytest.approx(40.0)
    assert s["processes_per_host"] == 1 and s["hosts"] == 50  # 350 vehicles a host: one process of 200
    assert s["routers"] == math.ceil(10000 / 700) == 15  # the router's CPU before its sessions
    assert s["router_cores"] == pytest.approx(10.0)
    assert s["sessions"] == 50 + 10000
    assert (s["mesh_full"], s["mesh_ring"]) == (15 * 14 // 2, 15)
    assert s["mavlink_links"] == 10000 and s["mavlink_datagrams_s"] == pytest.approx(600000)
    assert s["host_traffic"][0] == pytest.approx(200 * 8680 * 8 / 1e6) and s["host_traffic"][1] == 1
    assert s["router_traffic"][0] == pytest.approx(10000 / 15 * 15200 * 8 / 1e6)


def test_the_bottleneck_follows_the_figures():
    router_bound = sizing(10000, Measured(**{**FIGURES.__dict__, "router_ms": 5.0}))
    assert router_bound["bottleneck"] == "a router's CPU"  # 140 vehicles a router, fewer than a loop's 200
    assert router_bound["routers"] == math.ceil(10000 / 140)
    host_bound = sizing(10000, FIGURES, Assume(cores=1.0, headroom=0.5, loop_budget=0.9))
    assert host_bound["bottleneck"] == "a host's cores (arbiters)"  # 125 against the loop's 360
    assert host_bound["per_process"] == 125 and host_bound["processes"] == 80 and host_bound["hosts"] == 80
    fat = sizing(10000, Measured(**{**FIGURES.__dict__, "mavlink_bytes": 1e6}))  # 1 MB/s a vehicle
    assert fat["bottleneck"] == "a network link at an arbiter host (MAVLink)"
    assert fat["per_process"] == math.floor(1e9 / 8 * 0.7 / (1e6 + 28 * 60))


def test_what_a_run_held_caps_a_process_and_what_it_did_not_measure_limits_nothing():
    held = sizing(10000, Measured(**{**FIGURES.__dict__, "held": 100}))
    assert held["per_process"] == 100 and held["processes"] == 100
    assert held["processes_per_host"] == 3 and held["hosts"] == 34  # 350 a host: three of 100
    unrouted = sizing(10000, Measured(arbiter_ms=4.0, loop_ms=2.5))
    limits = dict(unrouted["limits"])
    for name in ("a router's CPU", "a network link at a router (Zenoh)", "a network link at an arbiter host (MAVLink)"):
        assert limits[name] == math.inf
    assert unrouted["routers"] == math.ceil(10000 / (1000 / (1 + 1 / 200)))  # the sessions alone: 11
    assert unrouted["bottleneck"] == "an arbiter process's loop thread"


def test_figures_parse_and_refuse():
    m = parse_figures("arbiter_ms=4, loop_ms=2.5,held=200", Measured)
    assert (m.arbiter_ms, m.loop_ms, m.held, math.isnan(m.router_ms)) == (4.0, 2.5, 200, True)
    assert parse_figures("cores=8", Assume).cores == 8.0
    for bad in ("loop_ms=2", "arbiter_ms=4,loop_ms=x", "arbiter_ms=4,loop_ms=-1", "arbiter_ms=4,loop_ms=nan",
                "arbiter_ms=4,loop_ms=2,held=1.5", "arbiter_ms=4,loop_ms=2,speed=3", "arbiter_ms"):
        with pytest.raises(ValueError):
            parse_figures(bad, Measured)


def test_figures_print_a_sizing_or_refuse_in_one_line(capsys):
    assert main(["--figures", "arbiter_ms=4,loop_ms=2.5,router_ms=1,mavlink_datagrams=60,mavlink_bytes=7000,"
                 "zenoh_bytes=10000,zenoh_segments=100", "--sizing", "10000"]) == 0
    out, _ = capsys.readouterr()
    assert "50 arbiter processes of 200 vehicles" in out and "15 router(s)" in out
    assert "first bottleneck: an arbiter process's loop thread" in out
    for argv in (["--figures", "loop_ms=1"], ["--assume", "cores=two"], ["--assume", "headroom=0"],
                 ["--figures", "arbiter_ms=4,loop_ms=2", "--sizing", "0"]):
        assert main(argv) == 2, argv
        out, err = capsys.readouterr()
        assert out == "" and err.count("\n") == 1 and err.startswith("bench.fleet: "), (argv, err)


def _run(p99, drops, cost=4.0, loop_ms=2.0, router=True) -> dict:
    return {"p99_ms": p99, "drops": drops, "cost_ms": cost, "loop_ms": loop_ms, "router_ms": 1.0, "router": router,
            "mavlink_datagrams": 62.0, "mavlink_bytes": 6900.0, "zenoh_bytes": 10800.0, "zenoh_segments": 90.0}


def test_a_layouts_figures_are_its_rounds_medians_and_held_only_if_every_round_held():
    m = measured_of([_run(3.0, 0, cost=3.0), _run(4.0, 0, cost=5.0), _run(4.9, 0, cost=4.5)], 100)
    assert (m.arbiter_ms, m.held, m.zenoh_bytes) == (4.5, 100, 10800.0)
    assert measured_of([_run(3.0, 0), _run(5.0, 0)], 100).held == 0  # p99 5 ms is not under 5
    assert measured_of([_run(3.0, 0), _run(3.0, 1)], 100).held == 0
    assert measured_of([_run(3.0, 0), _run(None, 0)], 100).held == 0
    peers = measured_of([_run(3.0, 0, router=False)], 100)
    assert math.isnan(peers.zenoh_bytes) and math.isnan(peers.zenoh_segments)  # not a router's traffic


def test_ratio_of_medians_and_of_each_round():
    side, base = [_run(2.0, 0), _run(6.0, 0), _run(9.0, 0)], [_run(4.0, 0), _run(3.0, 0), _run(3.0, 0)]
    assert ratio_text(side, base, "p99_ms") == "2.00 (rounds 0.50, 2.00, 3.00)"
    assert ratio_text([_run(None, 0)], [_run(1.0, 0)], "p99_ms") == "-"


def test_tcp_traffic_counts_a_listeners_connections():
    with socket.create_server(("127.0.0.1", 0)) as listener:
        port = listener.getsockname()[1]
        before = tcp_traffic([port])
        with socket.create_connection(("127.0.0.1", port)) as client:
            server, _ = listener.accept()
            with server:
                client.sendall(b"x" * 1000)
                got = 0
                while got < 1000:
                    got += len(server.recv(4096))
                server.sendall(b"y" * 300)
                got = 0
                while got < 300:
                    got += len(client.recv(4096))
                after = tcp_traffic([port])
                other = tcp_traffic([client.getsockname()[1] + 1 if client.getsockname()[1] + 1 != port else 1])
    assert before == {"bytes_in": 0, "bytes_out": 0, "segments_in": 0, "segments_out": 0}
    # the listener's side only: in is what the client sent, out what the listener answered
    assert (after["bytes_in"], after["bytes_out"]) == (1000, 300)
    assert after["segments_in"] >= 1 and after["segments_out"] >= 1
    assert other["bytes_in"] == 0


def test_rows_label_a_layout():
    assert fleet._label(2, 200, True) == "2x100" and fleet._label(2, 200, False) == "200"
