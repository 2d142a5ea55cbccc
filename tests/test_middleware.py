"""The nodes' discovery range and Fast DDS transports (``runtime.configure_middleware``).

Properties checked (no DDS: the decision is a function of the environment;
the processes that live by it are checked in tests/test_realtime.py and
tests/test_netns.py, and the stall figures are ``phaser-ros bench stall``):

* ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is never restricted behind the user's
  back: unset stays unset (SUBNET, the ROS 2 default, reported as such), a
  set value is kept, except LOCALHOST, which is handed to rmw as SUBNET with
  the localhost profile doing localhost discovery itself;
* every automatic range gets a UDP-only profile (no shared memory), also
  with the user's ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` and LOCALHOST (rmw
  would add shared memory back: the measured defect);
* the user's own settings win -- a profile file, builtin transports with
  shared memory, ``PHASER_ROS_FASTDDS_PROFILE=off``, another RMW -- and where
  they keep shared memory the line says a ~333 ms stall is possible;
* the shipped profiles are well-formed Fast DDS XML without a shared-memory
  transport and with the builtin transports off;
* the ``runtime`` diagnostics check is WARN exactly when shared memory is
  mapped, and names the reason.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from phaser_ros.ros import runtime
from phaser_ros.ros.diagnostics import OK, WARN, Status

RANGE = "ROS_AUTOMATIC_DISCOVERY_RANGE"
PROFILE = "FASTRTPS_DEFAULT_PROFILES_FILE"
BUILTIN = "FASTDDS_BUILTIN_TRANSPORTS"

#: environment -> (profile file applied or None, range handed to rmw or None = unset,
#: stall risk said)
CASES = [
    ({}, "fastdds_udp.xml", None, False),
    ({RANGE: "SUBNET"}, "fastdds_udp.xml", "SUBNET", False),
    ({RANGE: "LOCALHOST"}, "fastdds_localhost.xml", "SUBNET", False),
    ({RANGE: "localhost"}, "fastdds_localhost.xml", "SUBNET", False),
    ({RANGE: "LOCALHOST", "ROS_STATIC_PEERS": "10.0.0.2"}, "fastdds_localhost_peers.xml",
     "SUBNET", False),
    ({RANGE: "SUBNET", "ROS_STATIC_PEERS": "10.0.0.2"}, "fastdds_udp.xml", "SUBNET", False),
    ({RANGE: "SYSTEM_DEFAULT"}, "fastdds_udp.xml", "SYSTEM_DEFAULT", False),
    ({RANGE: "OFF"}, None, "OFF", False),
    # the defect: UDPv4 alone does not keep shared memory off with LOCALHOST
    ({RANGE: "LOCALHOST", BUILTIN: "UDPv4"}, "fastdds_localhost.xml", "SUBNET", False),
    ({RANGE: "LOCALHOST", BUILTIN: "UDPv4", "ROS_STATIC_PEERS": "10.0.0.2"},
     "fastdds_localhost_peers.xml", "SUBNET", False),
    # with SUBNET (or unset) the user's UDPv4 does what it says: left to them, no risk
    ({BUILTIN: "UDPv4"}, None, None, False),
    ({RANGE: "SUBNET", BUILTIN: "UDPv4"}, None, "SUBNET", False),
    ({RANGE: "LOCALHOST", BUILTIN: "UDPv6"}, None, "LOCALHOST", True),
    ({BUILTIN: "SHM"}, None, None, True),
    ({RANGE: "LOCALHOST", BUILTIN: "DEFAULT"}, None, "LOCALHOST", True),
    ({BUILTIN: "LARGE_DATA"}, None, None, True),
    ({"PHASER_ROS_FASTDDS_PROFILE": "off"}, None, None, True),
    ({RANGE: "LOCALHOST", "PHASER_ROS_FASTDDS_PROFILE": "OFF"}, None, "LOCALHOST", True),
    ({"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}, None, None, False),
]


@pytest.mark.parametrize("env, profile, handed, risk", CASES,
                         ids=[" ".join(f"{k}={v}" for k, v in c[0].items()) or "nothing set"
                              for c in CASES])
def test_decision_table(env, profile, handed, risk):
    before = dict(env)
    got = dict(env)
    line = runtime.configure_middleware(got)
    assert runtime.MIDDLEWARE is not None and runtime.MIDDLEWARE.line == line
    if profile is None:
        assert got.get(PROFILE) == before.get(PROFILE), line
        assert runtime.MIDDLEWARE.profile == ""
    else:
        assert got[PROFILE] == str(runtime.fastdds_profile_path(
            "LOCALHOST+peers" if "peers" in profile else
            {"fastdds_udp.xml": "SUBNET", "fastdds_localhost.xml": "LOCALHOST"}[profile]))
        assert runtime.MIDDLEWARE.profile == profile and profile in line
        assert "no shared memory" in line
    assert got.get(RANGE) == handed, line
    assert bool(runtime.MIDDLEWARE.risk) is risk, line
    assert ("stall this node's publishers (its loop) ~333 ms" in line) is risk, line
    if RANGE not in before:
        assert "unset: SUBNET, the ROS 2 default" in line
        assert runtime.MIDDLEWARE.discovery_range == "SUBNET"
    else:
        assert f"{RANGE}={before[RANGE]} (set by the environment)" in line
    # the other variables the user set are untouched
    for key, value in before.items():
        if key != RANGE:
            assert got[key] == value


def test_a_users_profile_file_wins(tmp_path):
    mine = tmp_path / "mine.xml"
    mine.write_text("<profiles/>")
    for key in runtime.USER_PROFILE_ENV:
        for rng in ({}, {RANGE: "LOCALHOST"}, {RANGE: "SUBNET", BUILTIN: "UDPv4"}):
            env = {key: str(mine), **rng}
            line = runtime.configure_middleware(env)
            assert env[key] == str(mine) and env.get(RANGE) == rng.get(RANGE), line
            assert runtime.MIDDLEWARE.profile == "" and f"{key}={mine}" in line
            if key != PROFILE:
                assert PROFILE not in env


def test_unknown_range_is_left_to_rcl():
    env = {RANGE: "GALAXY"}
    line = runtime.configure_middleware(env)
    assert env == {RANGE: "GALAXY"} and "unknown range 'GALAXY'" in line


NS = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


@pytest.mark.parametrize("key", ["LOCALHOST", "LOCALHOST+peers", "SUBNET", "SYSTEM_DEFAULT"])
def test_shipped_profiles_are_udp_only(key):
    root = ET.parse(runtime.fastdds_profile_path(key)).getroot()
    types = [t.text for t in root.iterfind(".//p:transport_descriptor/p:type", NS)]
    assert types == ["UDPv4"]
    (participant,) = root.iterfind("p:participant", NS)
    assert participant.get("is_default_profile") == "true"
    assert participant.find("p:rtps/p:useBuiltinTransports", NS).text == "false"
    ids = [t.text for t in participant.iterfind("p:rtps/p:userTransports/p:transport_id", NS)]
    assert ids == [t.text for t in root.iterfind(".//p:transport_descriptor/p:transport_id", NS)]
    peers = [a.text for a in participant.iterfind(".//p:initialPeersList//p:address", NS)]
    whitelist = [a.text for a in root.iterfind(".//p:interfaceWhiteList/p:address", NS)]
    if key.startswith("LOCALHOST"):  # unicast discovery from 127.0.0.1, no multicast locator
        assert peers == ["127.0.0.1"]
        assert participant.find(".//p:metatrafficUnicastLocatorList", NS) is not None
        assert whitelist == (["127.0.0.1"] if key == "LOCALHOST" else [])
    else:
        assert peers == [] and whitelist == []


def test_fastdds_profile_path_refuses_an_unknown_range():
    with pytest.raises(ValueError, match="OFF"):
        runtime.fastdds_profile_path("OFF")


def test_runtime_check_warns_exactly_when_shared_memory_is_mapped(monkeypatch):
    runtime.configure_middleware({BUILTIN: "SHM"})
    segments = {"value": []}
    monkeypatch.setattr(runtime, "shared_memory_segments", lambda pid="self": segments["value"])
    check = runtime.RuntimeCheck(lambda: "SCHED_FIFO priority 50 refused (EPERM); normal "
                                         "scheduling; nice 0")
    stat = Status()
    check.run(stat, 0.0)
    assert stat.level == OK and stat.value("Shared-memory segments mapped") == "0"
    assert "SCHED_FIFO refused" in stat.message
    assert stat.value("Loop thread scheduling").startswith("SCHED_FIFO priority 50 refused")
    segments["value"] = ["/dev/shm/fastrtps_port7411", "/dev/shm/fastrtps_0123"]
    stat = Status()
    check.run(stat, 1.0)
    assert stat.level == WARN and stat.value("Shared-memory segments mapped") == "2"
    assert "FASTDDS_BUILTIN_TRANSPORTS=SHM keeps" in stat.message and "333 ms" in stat.message


def test_shared_memory_segments_are_read_from_the_process_maps(tmp_path):
    """A process mapping a file named like a Fast DDS segment is seen, also once the file
    is unlinked (still mapped: "(deleted)" in its maps line); an unknown pid gives []."""
    import os
    import subprocess
    import sys

    name = f"/dev/shm/fastrtps_phaser_test_{os.getpid()}"
    code = ("import mmap, os, sys, time\n"
            "fd = os.open(sys.argv[1], os.O_CREAT | os.O_RDWR, 0o600); os.ftruncate(fd, 4096)\n"
            "m = mmap.mmap(fd, 4096)\n"
            "if sys.argv[2] == 'unlink': os.unlink(sys.argv[1])\n"
            "print('mapped', flush=True); time.sleep(60)\n")
    for how in ("keep", "unlink"):
        proc = subprocess.Popen([sys.executable, "-c", code, name, how], stdout=subprocess.PIPE,
                                text=True)
        try:
            assert proc.stdout.readline().strip() == "mapped"
            assert runtime.shared_memory_segments(proc.pid) == [name], how
        finally:
            proc.kill()
            proc.wait()
            if os.path.exists(name):
                os.unlink(name)
    assert runtime.shared_memory_segments(2 ** 22 + 1) == []  # no such process
