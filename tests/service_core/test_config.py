"""The config loader: defaults are loopback-only; every error names its key."""

import re

import pytest

from solenoid_service.config import load_config, parse_config
from solenoid_service.errors import ConfigError


def test_defaults_are_loopback_and_no_multicast_scouting():
    cfg = parse_config({})
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert cfg.zenoh.multicast_scouting is False
    assert cfg.estimation.inductance_method == "impedance"


def test_full_config_round_trip(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("""
[service]
name = "rig-a"
prefix = "lab/solenoid"
[[can]]
interface = "socketcan"
channel = "vcan0"
bitrate = 1000000
data_bitrate = 5000000
[[can]]
interface = "udp_multicast"
channel = "239.74.163.2"
[can.options]
hop_limit = 0
[zenoh]
connect = ["tcp/127.0.0.1:7447"]
listen = []
[estimation]
inductance_method = "eq18"
force_estimator = "direct"
[[board]]
serial = 1001
name = "left-finger"
""")
    cfg = load_config(p)
    assert cfg.name == "rig-a" and cfg.prefix == "lab/solenoid"
    assert [c.channel for c in cfg.can] == ["vcan0", "239.74.163.2"]
    assert cfg.can[1].options == {"hop_limit": 0}
    assert cfg.board_override(1001, 3, 0).name == "left-finger"
    assert cfg.estimation.force_estimator == "direct"


@pytest.mark.parametrize(
    "data,key",
    [
        ({"estimation": {"inductance_method": "magic"}}, "estimation.inductance_method"),
        ({"can": [{"channel": 3}]}, "can[0].channel"),
        ({"can": [{"fd": False}]}, "can[0].fd"),
        ({"limits": {"current_a_max": -1.0}}, "limits.current_a_max"),
        ({"limits": {"current_a_max": float("nan")}}, "limits.current_a_max"),
        ({"stream": {"rate_sps": 20500}}, "stream.rate_sps"),
        ({"keepalive": {"period_s": 1.0, "board_watchdog_ms": 500}}, "keepalive.period_s"),
        ({"service": {"prefix": "a/*"}}, "service.prefix"),
        ({"service": {"colour": "red"}}, "service"),
        ({"board": [{"name": "x"}]}, "board[0]"),
        ({"board": [{"node": 40}]}, "board[0].node"),
        ({"zenoh": {"config_file": "/nonexistent.json5"}}, "zenoh.config_file"),
        ({"surprise": 1}, "top level"),
    ],
)
def test_errors_name_the_key(data, key):
    with pytest.raises(ConfigError) as ei:
        parse_config(data)
    assert str(ei.value).startswith(key)


def test_unreadable_and_invalid_toml(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[service\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_zenoh_config_sources(tmp_path):
    import zenoh

    f = tmp_path / "z.json5"
    f.write_text(
        '{ mode: "peer", scouting: { multicast: { enabled: false } }, listen: { endpoints: ["tcp/127.0.0.1:17499"] } }'
    )
    cfg = parse_config({})
    # Zenoh's own environment variable is honoured when the service config names no file...
    z = cfg.zenoh.to_zenoh(env={zenoh.Config.DEFAULT_CONFIG_PATH_ENV: str(f)})
    assert "17499" in z.get_json("listen/endpoints")
    # ...and the built-in default is loopback only
    z = cfg.zenoh.to_zenoh(env={})
    assert "127.0.0.1:7447" in z.get_json("listen/endpoints")
    assert z.get_json("scouting/multicast/enabled") == "false"
    bad = tmp_path / "bad.json5"
    bad.write_text("{ this is not json5")
    with pytest.raises(ConfigError, match="ZENOH_CONFIG"):
        cfg.zenoh.to_zenoh(env={zenoh.Config.DEFAULT_CONFIG_PATH_ENV: str(bad)})


@pytest.mark.parametrize(
    "table, key",
    [
        ({"cpu_affinity": [-1]}, "realtime.cpu_affinity"),
        ({"cpu_affinity": [0, 0]}, "realtime.cpu_affinity"),
        ({"cpu_affinity": "0"}, "realtime.cpu_affinity"),
        ({"scheduling_policy": "deadline"}, "realtime.scheduling_policy"),
        ({"scheduling_policy": "fifo", "scheduling_priority": 0}, "realtime.scheduling_priority"),
        ({"scheduling_policy": "rr", "scheduling_priority": 100}, "realtime.scheduling_priority"),
        ({"scheduling_priority": 5}, "realtime.scheduling_priority"),
        ({"lock_memory": 1}, "realtime.lock_memory"),
        ({"lock": True}, "realtime"),
    ],
)
def test_realtime_table_is_validated(table, key):
    with pytest.raises(ConfigError, match=re.escape(key)):
        parse_config({"realtime": table})


def test_realtime_defaults_and_fifo_priority():
    assert parse_config({}).realtime == parse_config({"realtime": {}}).realtime
    rt = parse_config({"realtime": {"scheduling_policy": "fifo"}}).realtime
    assert (rt.scheduling_policy, rt.scheduling_priority, rt.cpu_affinity, rt.lock_memory) == ("fifo", 1, (), False)
