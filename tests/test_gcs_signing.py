"""MAVLink 2 signing of the ground-station link at the codec level: pymavlink senders with and
without the key against the vehicle's receive path (``GcsLink.receive``, the bytes of one
datagram, no socket) and its autopilot; what the vehicle signs; the key file; the CLI's refusal
of a bad key file. The flight with real MAVProxy is tests/test_gcs_mavproxy.py."""

from __future__ import annotations

import hashlib
import json
import time

import pytest

from comms.frames import LocalTangent
from comms.gcs import (
    CLOCK_SAVE_MARGIN,
    CLOCK_SAVE_PERIOD_S,
    NEW_STREAM_MAX_AGE,
    GcsKey,
    GcsLink,
    read_gcs_key_file,
    signing_timestamp,
)
from comms.mavlink import mav
from flightstack.autopilot import Autopilot, Mode
from flightstack.errors import ConfigError
from flightstack.params import param_specs
from flightstack.paramtable import ParamTable

KEY = GcsKey.from_passphrase("correct horse battery staple")
OTHER = GcsKey.from_passphrase("another swarm")
GCS_ADDR = ("127.0.0.1", 40000)


def _sender(key: GcsKey | None, timestamp: int | None = None, sysid: int = 255):
    """A ground station's pymavlink packer (comp 190), signing under ``key`` if given."""
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=190)
    if key is not None:
        m.signing.secret_key = key.secret
        m.signing.sign_outgoing = True
        m.signing.link_id = 0
        m.signing.timestamp = signing_timestamp(time.time()) if timestamp is None else timestamp
    return m


def _arm(packer) -> bytes:
    return mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0,
                                            0, 0, 0, 0, 0).pack(packer)


def _param_set(packer, value: float) -> bytes:
    return mav.MAVLink_param_set_message(1, 1, b"POS_ETA1", value,
                                         mav.MAV_PARAM_TYPE_REAL32).pack(packer)


def _set_mode(packer) -> bytes:   # SET_MODE to HOLD (PX4 AUTO.LOITER)
    return mav.MAVLink_set_mode_message(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                        (4 << 16) | (3 << 24)).pack(packer)


@pytest.fixture()
def ap(paper_scenario):
    """A vehicle's autopilot on the ground, ready to arm (one snapshot seen)."""
    import numpy as np

    from flightstack.autopilot import Snapshot

    a = Autopilot(0, ParamTable(param_specs(paper_scenario)),
                  LocalTangent(47.397742, 8.545594, 488.0))
    a.mode = Mode.POSCTL
    a.watch(Snapshot(1_000_000, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3),
                     np.zeros(4), np.full(4, 1000.0), 1.0, 1.0, 0.1, False, False, 1.0))
    return a


def _obey(ap, link: GcsLink, data: bytes) -> list:
    """The vehicle's receive path for one datagram: what passes is handled; the replies."""
    return [r for m in link.receive(data, GCS_ADDR) for r in ap.handle(m, 1.0, 0.0)]


def test_signed_commands_obeyed_unsigned_and_foreign_refused(ap):
    """GIVEN a link with the swarm key
    WHEN an unsigned sender, then one signing under another key, send PARAM_SET, arm and
    SET_MODE, and then a sender with the key sends the same
    THEN the first six are dropped before the autopilot (no reply, nothing changed, counted
    unsigned 3 / bad_signature 3, no peer learnt) and the signed ones obeyed (parameter set,
    armed, HOLD) with the sender learnt as a peer."""
    link = GcsLink(0, None, key=KEY)
    before = ap.params.get("POS_ETA1")
    for packer in (_sender(None), _sender(OTHER)):
        for data in (_param_set(packer, 2.5), _arm(packer), _set_mode(packer)):
            assert _obey(ap, link, data) == []
    assert (link.unsigned, link.bad_signature, link.replayed, link.received) == (3, 3, 0, 0)
    assert ap.params.get("POS_ETA1") == before and not ap.armed and ap.mode == Mode.POSCTL
    assert link.peers == [] and ap.counters["refused"] == 0
    good = _sender(KEY)
    assert [r.get_type() for r in _obey(ap, link, _param_set(good, 2.5))] == ["PARAM_VALUE"]
    assert ap.params.get("POS_ETA1") == pytest.approx(2.5)
    (ack,) = _obey(ap, link, _arm(good))
    assert ack.result == mav.MAV_RESULT_ACCEPTED and ap.armed
    _obey(ap, link, _set_mode(good))
    assert ap.mode == Mode.HOLD
    assert link.received == 3 and link.peers == [GCS_ADDR]


def test_replays_and_old_timestamps_refused(ap):
    """GIVEN a link with the key and a signed arm command it accepted
    WHEN the same bytes come again, a frame of the same stream with an older timestamp, and a
    new stream stamped more than a minute before the link's clock
    THEN all three are refused as replayed and not obeyed; a fresh frame of the stream passes."""
    link = GcsLink(0, None, key=KEY)
    now = signing_timestamp(time.time())
    packer = _sender(KEY, timestamp=now)
    first = _arm(packer)
    assert len(link.receive(first, GCS_ADDR)) == 1
    disarm = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0,
                                              0, 0, 0, 0, 0)
    old = disarm.pack(_sender(KEY, timestamp=now - 5))            # same stream, older
    stale_stream = _arm(_sender(KEY, timestamp=now - NEW_STREAM_MAX_AGE - 1000, sysid=200))
    for data in (first, old, stale_stream):
        assert _obey(ap, link, data) == []
    assert (link.replayed, link.bad_signature, link.unsigned) == (3, 0, 0)
    assert not ap.armed
    assert len(link.receive(_arm(packer), GCS_ADDR)) == 1          # the stream goes on


def test_a_forged_future_timestamp_does_not_lock_the_stream_out(ap):
    """GIVEN a genuine ground station's stream (sys 255, comp 190, link 0)
    WHEN an attacker without the key sends a frame of that stream with a far-future timestamp
    and a wrong signature
    THEN it is refused (bad_signature) and the genuine stream's next frame still passes
    (pymavlink alone would record the forged timestamp and refuse every genuine frame after)."""
    link = GcsLink(0, None, key=KEY)
    genuine = _sender(KEY)
    assert len(link.receive(_arm(genuine), GCS_ADDR)) == 1
    forged = _arm(_sender(OTHER, timestamp=2 ** 47))
    assert link.receive(forged, GCS_ADDR) == [] and link.bad_signature == 1
    assert len(link.receive(_arm(genuine), GCS_ADDR)) == 1
    assert link.replayed == 0


def test_without_a_key_nothing_changes(ap):
    """GIVEN a link without a key (the default) WHEN unsigned and signed frames arrive
    THEN both are handed on (pymavlink without a key does not check signatures), and what the
    autopilot packs is unsigned, as before signing existed."""
    link = GcsLink(0, None)
    assert len(link.receive(_arm(_sender(None)), GCS_ADDR)) == 1
    assert len(link.receive(_arm(_sender(OTHER)), GCS_ADDR)) == 1
    link.sign_outgoing(ap.mav)
    hb = ap.pack([ap._heartbeat()])[0]
    assert hb[2] & mav.MAVLINK_IFLAG_SIGNED == 0
    assert link.counters()["signed"] is False and link.counters()["unsigned"] == 0


def test_the_vehicle_signs_what_it_sends_with_a_wall_clock_timestamp(ap, paper_scenario):
    """GIVEN a link with the key and the autopilot's packer signing under it
    WHEN it packs telemetry, and then a second link (a restarted vehicle) packs more
    THEN every frame is signed and verifies under the key in a ground station's parser (which
    also checks the stream's timestamps), stamped within a second of the wall clock, and the
    restarted vehicle's timestamps are above the first one's last (no reset to zero)."""
    link = GcsLink(0, None, key=KEY)
    link.sign_outgoing(ap.mav)
    t0 = signing_timestamp(time.time())
    frames = ap.pack([ap._heartbeat(), ap._heartbeat(),
                      mav.MAVLink_statustext_message(6, b"hello", 0, 0)])
    gcs = mav.MAVLink(None)
    gcs.signing.secret_key = KEY.secret
    gcs.signing.timestamp = t0
    stamps = []
    for f in frames:
        assert f[2] & mav.MAVLINK_IFLAG_SIGNED
        (m,) = gcs.parse_buffer(f)
        assert m.get_type() != "BAD_DATA" and m.get_srcSystem() == 1
        stamps.append(int.from_bytes(f[-12:-6], "little"))
    assert stamps == sorted(set(stamps))
    assert abs(stamps[0] - t0) < 100_000
    ap2 = Autopilot(0, ParamTable(param_specs(paper_scenario)), ap.tangent)
    link2 = GcsLink(0, None, key=KEY)
    link2.sign_outgoing(ap2.mav)
    (f2,) = ap2.pack([ap2._heartbeat()])
    assert int.from_bytes(f2[-12:-6], "little") > stamps[-1]
    (m2,) = gcs.parse_buffer(f2)
    assert m2.get_type() == "HEARTBEAT"


def test_setup_signing_does_not_change_the_key(ap):
    """GIVEN a signed link WHEN a correctly signed SETUP_SIGNING (MAVProxy's `signing setup`)
    brings another key THEN the vehicle keeps its key: the key comes from the file only."""
    link = GcsLink(0, None, key=KEY)
    good = _sender(KEY)
    setup = mav.MAVLink_setup_signing_message(1, 1, list(OTHER.secret), 1).pack(good)
    assert [r for m in link.receive(setup, GCS_ADDR) for r in ap.handle(m, 1.0)] == []
    assert link.parser.signing.secret_key == KEY.secret
    assert link.receive(_arm(_sender(OTHER)), GCS_ADDR) == []
    assert len(link.receive(_arm(good), GCS_ADDR)) == 1


def test_passphrase_key_is_mavproxys():
    """GcsKey.from_passphrase equals MAVProxy's own passphrase_to_key (its installed module),
    and the documented shell recipe (sha256sum of the passphrase) writes the same hex."""
    from MAVProxy.modules.mavproxy_signing import SigningModule

    phrase = "correct horse battery staple"
    assert SigningModule.passphrase_to_key(None, phrase) == KEY.secret
    assert hashlib.sha256(phrase.encode()).hexdigest() == KEY.secret.hex()


def test_key_file_read_and_refused(tmp_path):
    """GIVEN key files WHEN read THEN 64 hex digits at mode 0600 give the key (fingerprint
    only in repr); missing, loose mode, not hex, or not 32 bytes: ConfigError naming the file."""
    good = tmp_path / "gcs.key"
    good.write_text(KEY.secret.hex() + "\n")
    good.chmod(0o600)
    k = read_gcs_key_file(good)
    assert k.secret == KEY.secret and KEY.secret.hex() not in repr(k)
    cases = {"missing.key": None, "loose.key": (KEY.secret.hex(), 0o644),
             "text.key": ("correct horse battery staple", 0o600),
             "short.key": ("ab" * 16, 0o600)}
    for name, spec in cases.items():
        p = tmp_path / name
        if spec is not None:
            p.write_text(spec[0])
            p.chmod(spec[1])
        with pytest.raises(ConfigError) as e:
            read_gcs_key_file(p)
        assert str(p) in str(e.value) and "gcs_key" in str(e.value)


def test_cli_refuses_a_bad_gcs_key_file(tmp_path, capsys):
    """GIVEN `flightstack run --gcs-key` and `flightstack vehicle --gcs-key` with a bad file
    WHEN run THEN exit 2 with `error: FILE: gcs_key = ...: REASON`, no traceback, nothing
    started."""
    from flightstack import cli

    bad = tmp_path / "gcs.key"
    bad.write_text("zz" * 32)
    bad.chmod(0o600)
    assert cli.main(["run", "--out", str(tmp_path / "r"), "--duration", "0.1",
                     "--no-progress", "--gcs-key", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"error: {bad}: gcs_key = " in err and "not hexadecimal" in err
    assert "Traceback" not in err and not (tmp_path / "r" / "pids.json").exists()
    bus = tmp_path / "bus.key"
    bus.write_text("ab" * 32)
    bus.chmod(0o600)
    bad.chmod(0o644)
    assert cli.main(["vehicle", "--id", "0", "--out", str(tmp_path / "v"), "--bus-key",
                     str(bus), "--gcs-key", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"error: {bad}: gcs_key = " in err and "chmod 600" in err and "Traceback" not in err


def test_scenario_gcs_key_is_relative_to_the_scenario(tmp_path, repo_root, capsys):
    """GIVEN a scenario whose `[firmware] gcs_key` names a file beside it that is missing
    WHEN `flightstack run` starts THEN exit 2 naming that file (resolved from the scenario's
    folder, not the working directory)."""
    from flightstack import cli

    d = tmp_path / "scn"
    d.mkdir()
    (d / "quad_1200g.toml").write_text((repo_root / "scenarios" / "quad_1200g.toml").read_text())
    (d / "paper.toml").write_text((repo_root / "scenarios" / "paper.toml").read_text()
                                  + '\n[firmware]\ngcs_key = "keys/gcs.key"\n')
    assert cli.main(["run", "--scenario", str(d / "paper.toml"), "--out", str(tmp_path / "r"),
                     "--duration", "0.1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"error: {d / 'keys' / 'gcs.key'}: gcs_key = " in err and "no such file" in err
    assert "Traceback" not in err


def test_a_restarted_link_refuses_what_its_persisted_clock_covers(ap, tmp_path):
    """GIVEN a link with the key and a clock file that accepted a signed arm command, and a
    frame of another stream captured (never delivered) just before it closed
    WHEN a link is opened again on the same clock file (the vehicle restarted)
    THEN the replayed command and the captured frame are refused as replayed and not obeyed
    although both are within the one-minute rule; a frame stamped after the restart passes.
    Without the clock file (as before persistence) the same replays are accepted: the test
    sees the difference; a clock file of another key is ignored; a malformed one is refused."""
    clock = tmp_path / "vehicle_0.signing"
    now = signing_timestamp(time.time())
    first = _arm(_sender(KEY, timestamp=now))
    captured = _arm(_sender(KEY, timestamp=now + 10, sysid=200))
    link = GcsLink(0, None, key=KEY, clock_path=clock)
    assert len(link.receive(first, GCS_ADDR)) == 1
    link.save_clock()
    stored = json.loads(clock.read_text())
    assert stored["key"] == KEY.fingerprint and stored["timestamp"] >= now

    again = GcsLink(0, None, key=KEY, clock_path=clock)
    for data in (first, captured):
        assert _obey(ap, again, data) == []
    assert (again.replayed, again.bad_signature, again.unsigned) == (2, 0, 0)
    assert not ap.armed
    later = stored["timestamp"] + CLOCK_SAVE_MARGIN + 1
    assert len(again.receive(_arm(_sender(KEY, timestamp=later)), GCS_ADDR)) == 1

    fresh = GcsLink(0, None, key=KEY)                       # no persisted clock
    assert len(fresh.receive(first, GCS_ADDR)) == 1
    assert len(fresh.receive(captured, GCS_ADDR)) == 1
    other = tmp_path / "other.signing"
    other.write_text(json.dumps({"timestamp": stored["timestamp"], "key": OTHER.fingerprint}))
    assert len(GcsLink(0, None, key=KEY, clock_path=other).receive(first, GCS_ADDR)) == 1
    for bad in ("", "{\"timestamp\": -1, \"key\": \"x\"}", "[1, 2]", "{\"timestamp\": 1.5}"):
        other.write_text(bad)
        with pytest.raises(ConfigError, match="signing clock"):
            GcsLink(0, None, key=KEY, clock_path=other)


def test_the_clock_file_is_written_while_the_link_is_open(tmp_path):
    """GIVEN an open link with a key and a clock file WHEN it polls and then closes THEN the
    file holds the link's clock (written at most every CLOCK_SAVE_PERIOD_S while open, and on
    close); without a key no file is written."""
    clock = tmp_path / "c.signing"
    link = GcsLink(0, None, key=KEY, clock_path=clock, base_port=0, qgc_port=None)
    assert not clock.exists()                               # nothing written by a constructor
    with link:
        link.poll()
        assert json.loads(clock.read_text())["timestamp"] == link.parser.signing.timestamp
        time.sleep(CLOCK_SAVE_PERIOD_S + 0.05)
        link.poll()
        assert json.loads(clock.read_text())["timestamp"] == link.parser.signing.timestamp
    assert json.loads(clock.read_text())["timestamp"] == link.parser.signing.timestamp
    plain = tmp_path / "p.signing"
    with GcsLink(0, None, clock_path=plain, base_port=0, qgc_port=None) as unsigned:
        unsigned.poll()
    assert not plain.exists()
