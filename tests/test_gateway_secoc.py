"""Authenticated mode (thrustalloc_gateway.secoc): SecOC-style secured CAN FD frames.

Fuzzed with >= 1e5 hostile frames (forged, replayed, reordered, truncated, bit-flipped, random, other
keys, other IDs) that must all be rejected and counted by reason, interleaved with genuine ones that
must all be served; freshness across transmitter and receiver restarts; key-file and state-file errors.
"""

from __future__ import annotations

import functools
import os
import random
from pathlib import Path

import can
import cantools
import pytest
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC
from hypothesis import given, settings
from hypothesis import strategies as st

from thrustalloc_gateway import dbc as proto
from thrustalloc_gateway import secoc
from thrustalloc_gateway.codec import Codec, DbcError, Decoded, Reason, Rejected, crc8_h2f
from thrustalloc_gateway.secoc import (
    AuthenticatedCodec,
    Authenticator,
    FreshnessStore,
    KeyFileError,
    KeyRing,
    Profile,
    SecOCError,
    StateFileError,
    key_check_value,
    load_keys,
)

REPO = Path(__file__).resolve().parents[1]
CLASSIC_DBC = REPO / "models" / "can" / "thrustalloc.dbc"
K1 = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")  # RFC 4493's AES-CMAC test key
K2 = bytes.fromhex("000102030405060708090a0b0c0d0e0f")
IDS = [0x100, 0x281, 0x282, 0x283, 0x284]
NARROW = Profile(fv_trunc_bits=8, mac_trunc_bits=80)  # 8 + 1 + 1 + 10 = 20 bytes: profile-1-like freshness


@functools.cache
def classic_codec() -> Codec:
    return Codec.load(CLASSIC_DBC, 4)


def ring(key: bytes = K1, kid: int = 1) -> KeyRing:
    return KeyRing({kid: key}, kid)


class Clock:
    """Microseconds since 1970, settable."""

    def __init__(self, t: int = 1_800_000_000_000_000) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


# --- the MAC is AES-CMAC (checked against RFC 4493) and covers data ID | payload | complete FV ----------


def test_cmac_is_rfc4493() -> None:
    c = CMAC(algorithms.AES(K1))
    c.update(bytes.fromhex("6bc1bee22e409f96e93d7e117393172a"))
    assert c.finalize().hex() == "070a16b46b4d4144f79bdd9dd04a287c"


def test_frame_layout_and_data_to_authenticator() -> None:
    clock = Clock()
    tx = Authenticator(ring(), [0x100], clock=clock)
    payload = bytes(range(8))
    f = tx.protect(0x100, payload)
    assert len(f) == 24 and f[:8] == payload and f[8] == 1
    fv = clock.t  # clock-seeded: the first value is the time in microseconds
    assert int.from_bytes(f[9:16], "big") == fv & ((1 << 56) - 1)
    c = CMAC(algorithms.AES(K1))
    c.update((0x100).to_bytes(2, "big") + payload + fv.to_bytes(8, "big"))
    assert f[16:] == c.finalize()[:8]
    assert tx.tx_freshness(0x100) == fv + 1


def test_profile_lengths() -> None:
    assert Profile().frame_len == 24 and NARROW.frame_len == 20
    with pytest.raises(SecOCError, match="not a CAN FD data length"):
        Profile(fv_trunc_bits=8, mac_trunc_bits=64)
    with pytest.raises(SecOCError, match="multiple of 8"):
        Profile(fv_trunc_bits=12)
    with pytest.raises(SecOCError, match="mac_trunc_bits"):
        Profile(mac_trunc_bits=24)


def test_protect_misuse_raises() -> None:
    tx = Authenticator(ring(), [0x100])
    with pytest.raises(SecOCError, match="payload is 7 bytes"):
        tx.protect(0x100, bytes(7))
    with pytest.raises(SecOCError, match="no SecOC data ID"):
        tx.protect(0x101, bytes(8))
    with pytest.raises(SecOCError, match="16 bits"):
        Authenticator(ring(), {0x100: 0x10000})
    with pytest.raises(SecOCError, match="too large"):
        Authenticator(ring(), [0x100], profile=NARROW, block=200)


# --- the fuzz: >= 1e5 frames, every one classified exactly -----------------------------------------------


class Model:
    """What the receiver must answer for a genuine frame of complete freshness `fv` (the spec)."""

    def __init__(self) -> None:
        self.latest: dict[int, int] = {}
        self.accepted: dict[int, set[int]] = {}

    def expect(self, fid: int, fv: int) -> Reason | None:
        latest = self.latest.get(fid, 0)
        if fv > latest:
            self.latest[fid] = fv
            self.accepted.setdefault(fid, set()).add(fv)
            return None
        if latest - fv >= secoc.REPLAY_WINDOW or fv in self.accepted.get(fid, set()):
            return Reason.REPLAYED
        return Reason.REORDERED


def test_fuzz_hostile_frames_rejected_and_counted_genuine_served() -> None:
    rnd = random.Random(8)
    clock = Clock()
    tx = Authenticator(ring(), IDS, clock=clock)
    rx = Authenticator(KeyRing({1: K1}, 1), IDS)
    other_key_same_id = Authenticator(ring(K2, 1), IDS, clock=clock)
    other_key_id = Authenticator(ring(K2, 7), IDS, clock=clock)
    model = Model()
    expected: dict[str, int] = {}
    served = 0
    sent: dict[int, list[tuple[int, bytes]]] = {fid: [] for fid in IDS}  # genuine frames: (fv, data)
    held: list[tuple[int, int, bytes]] = []  # genuine frames delayed (reordering)
    n_frames = 0

    def deliver(fid: int, data: bytes, want: Reason | None, payload: bytes | None = None) -> None:
        nonlocal n_frames, served
        n_frames += 1
        res = rx.verify(fid, data)
        if want is None:
            assert res == payload, (fid, res)
            served += 1
        else:
            assert isinstance(res, Rejected) and res.reason is want, (fid, want, res)
            expected[want.value] = expected.get(want.value, 0) + 1

    def flip(data: bytes, bit: int) -> bytes:
        b = bytearray(data)
        b[bit // 8] ^= 1 << (bit % 8)
        return bytes(b)

    while n_frames < 110_000:
        fid = rnd.choice(IDS)
        payload = rnd.randbytes(8)
        fv = tx.tx_freshness(fid) or clock.t
        data = tx.protect(fid, payload)
        sent[fid].append((fv, data))
        clock.t += rnd.randrange(1, 20_000)
        kind = rnd.random()
        # hostile frames first (in transit, before or instead of the genuine one)
        if kind < 0.10:  # bit flip anywhere
            bit = rnd.randrange(24 * 8)
            want = Reason.UNKNOWN_KEY if 64 <= bit < 72 else Reason.BAD_MAC
            deliver(fid, flip(data, bit), want)
        elif kind < 0.15:  # forged MAC, or forged payload with the genuine MAC
            forged = data[:16] + rnd.randbytes(8) if rnd.random() < 0.5 else rnd.randbytes(8) + data[8:]
            deliver(fid, forged, Reason.BAD_MAC)
        elif kind < 0.20:  # random bytes of the right length
            r = rnd.randbytes(24)
            deliver(fid, r, Reason.BAD_MAC if r[8] == 1 else Reason.UNKNOWN_KEY)
        elif kind < 0.25:  # truncated, padded to another FD length, classic 8 bytes
            cut = rnd.choice([rnd.randrange(0, 24), 8, 32, 64])
            deliver(fid, (data + bytes(40))[:cut], Reason.WRONG_LENGTH)
        elif kind < 0.28:  # another key, same key ID / a key ID this node does not hold
            deliver(fid, other_key_same_id.protect(fid, payload), Reason.BAD_MAC)
            deliver(fid, other_key_id.protect(fid, payload), Reason.UNKNOWN_KEY)
        elif kind < 0.30:  # copied onto another ID (the data ID is in the MAC)
            deliver(rnd.choice([i for i in IDS if i != fid]), data, Reason.BAD_MAC)
        elif kind < 0.32:  # an ID without a data ID
            deliver(rnd.choice([0x101, 0x7FF, 0x0]), data, Reason.UNKNOWN_ID)
        # then the genuine frame: delivered, delayed (reordered), or lost
        g = rnd.random()
        if g < 0.05:
            held.append((fid, fv, data))
        elif g < 0.08:
            pass  # lost: the next one is accepted with a freshness gap
        else:
            deliver(fid, data, model.expect(fid, fv), payload)
        if held and rnd.random() < 0.3:  # a delayed frame turns up late
            hf, hv, hd = held.pop(rnd.randrange(len(held)))
            deliver(hf, hd, model.expect(hf, hv), hd[:8])
        if rnd.random() < 0.08 and len(sent[fid]) > 1:  # replay of something recorded
            rv, rd = rnd.choice(sent[fid][-200:])
            deliver(fid, rd, model.expect(fid, rv), rd[:8])
    assert n_frames >= 100_000
    assert rx.accepted == served
    assert dict(rx.rejected) == expected
    # every hostile kind was exercised, in numbers
    for reason in secoc.AUTH_REASONS:
        if reason is not Reason.OUT_OF_WINDOW:
            assert expected[reason.value] > 100, (reason, expected)
    assert served > 50_000
    print(f"{n_frames} frames: {served} served, rejected {dict(sorted(expected.items()))}")


def test_rejections_do_not_disturb_the_receiver() -> None:
    tx = Authenticator(ring(), [0x100])
    rx = Authenticator(ring(), [0x100])
    assert not isinstance(rx.verify(0x100, tx.protect(0x100, bytes(8))), Rejected)
    before = rx.rx_freshness(0x100)
    rnd = random.Random(1)
    for _ in range(2000):
        rx.verify(0x100, bytes(8) + b"\x01" + rnd.randbytes(15))
    assert rx.rx_freshness(0x100) == before
    assert rx.verify(0x100, tx.protect(0x100, bytes(8))) == bytes(8) and rx.rx_gap(0x100) == 1


@settings(max_examples=40, deadline=None)
@given(gaps=st.lists(st.integers(0, 200), min_size=1, max_size=60), seed=st.integers(0, 2**16))
def test_narrow_freshness_is_reconstructed_across_wraps(gaps: list[int], seed: int) -> None:
    """8 freshness bits on the wire (wrapping every 256 frames): the receiver reconstructs the complete
    value through any run of fewer than 256 lost frames; replays and reordering are still rejected."""
    rnd = random.Random(seed)
    tx = Authenticator(ring(), [0x100], profile=NARROW)
    rx = Authenticator(ring(), [0x100], profile=NARROW)
    last = None
    for gap in gaps:
        for _ in range(gap):
            tx.protect(0x100, bytes(8))  # lost
        fv = tx.tx_freshness(0x100) or 1  # not clock-seeded: a new transmitter starts at 1
        p = rnd.randbytes(8)
        f = tx.protect(0x100, p)
        assert rx.verify(0x100, f) == p
        assert rx.rx_freshness(0x100) == fv and rx.rx_gap(0x100) == (gap + 1 if last else fv)
        res = rx.verify(0x100, f)
        assert isinstance(res, Rejected) and res.reason is Reason.REPLAYED
        if last is not None:
            res = rx.verify(0x100, last)
            assert isinstance(res, Rejected) and res.reason in (Reason.REPLAYED, Reason.BAD_MAC)
        last = f


def test_narrow_freshness_limit_is_the_truncated_range() -> None:
    tx = Authenticator(ring(), [0x100], profile=NARROW)
    rx = Authenticator(ring(), [0x100], profile=NARROW)
    assert not isinstance(rx.verify(0x100, tx.protect(0x100, bytes(8))), Rejected)
    for _ in range(255):
        tx.protect(0x100, bytes(8))
    assert rx.verify(0x100, tx.protect(0x100, bytes(8))) == bytes(8)  # 255 lost: followed
    for _ in range(256):
        tx.protect(0x100, bytes(8))
    res = rx.verify(0x100, tx.protect(0x100, bytes(8)))  # 256 lost: the low bits alias; never accepted
    assert isinstance(res, Rejected) and res.reason is Reason.BAD_MAC


def test_acceptance_window_ahead() -> None:
    tx = Authenticator(ring(), [0x100])
    rx = Authenticator(ring(), [0x100], accept_ahead=10)
    assert not isinstance(rx.verify(0x100, tx.protect(0x100, bytes(8))), Rejected)  # first: reference
    for _ in range(10):
        tx.protect(0x100, bytes(8))
    before = rx.rx_freshness(0x100)
    res = rx.verify(0x100, tx.protect(0x100, bytes(8)))  # 11 ahead
    assert isinstance(res, Rejected) and res.reason is Reason.OUT_OF_WINDOW
    assert rx.rx_freshness(0x100) == before
    f = tx.protect(0x100, b"w" * 8)  # 12 ahead: still out; the window does not move on rejections
    res = rx.verify(0x100, f)
    assert isinstance(res, Rejected) and res.reason is Reason.OUT_OF_WINDOW


def test_key_rotation_accepts_every_key_in_the_ring() -> None:
    old = Authenticator(KeyRing({1: K1}, 1), [0x100])
    new = Authenticator(KeyRing({1: K1, 2: K2}, 2), [0x100])
    rx = Authenticator(KeyRing({1: K1, 2: K2}, 1), [0x100])
    assert rx.verify(0x100, old.protect(0x100, b"A" * 8)) == b"A" * 8
    f = new.protect(0x100, b"B" * 8)
    assert f[8] == 2 and rx.verify(0x100, f) == b"B" * 8


# --- restarts --------------------------------------------------------------------------------------------


def test_transmitter_restart_continues_above_from_its_lease(tmp_path: Path) -> None:
    state = tmp_path / "fv.json"
    clock = Clock()
    rx = Authenticator(ring(), IDS)
    tx = Authenticator(ring(), IDS, store=FreshnessStore(state), clock=clock, block=100)
    sent = [tx.protect(0x100, bytes([i]) * 8) for i in range(250)]  # three reservations
    for f in sent:
        assert not isinstance(rx.verify(0x100, f), Rejected)
    assert oct(state.stat().st_mode & 0o777) == "0o600"
    last = rx.rx_freshness(0x100)
    # kill -9 (no close), and a clock set back by an hour: the lease alone keeps freshness above
    clock.t -= 3_600_000_000
    tx2 = Authenticator(ring(), IDS, store=FreshnessStore(state), clock=clock, block=100)
    f = tx2.protect(0x100, b"R" * 8)
    assert rx.verify(0x100, f) == b"R" * 8
    assert 1 < rx.rx_gap(0x100) <= 100 and rx.rx_freshness(0x100) > last
    for old in sent[-5:]:
        res = rx.verify(0x100, old)
        assert isinstance(res, Rejected) and res.reason is Reason.REPLAYED
    # a clean stop records the exact next value: the restart skips nothing
    tx2.close()
    tx3 = Authenticator(ring(), IDS, store=FreshnessStore(state), clock=clock, block=100)
    assert rx.verify(0x100, tx3.protect(0x100, b"C" * 8)) == b"C" * 8 and rx.rx_gap(0x100) == 1


def test_transmitter_restart_without_state_relies_on_the_clock(tmp_path: Path) -> None:
    clock = Clock()
    rx = Authenticator(ring(), [0x100])
    tx = Authenticator(ring(), [0x100], store=FreshnessStore(tmp_path / "a.json"), clock=clock)
    for _ in range(1000):
        rx.verify(0x100, tx.protect(0x100, bytes(8)))
    clock.t += 2_000_000  # state file lost (a new disk); the clock went on: still above
    tx2 = Authenticator(ring(), [0x100], store=FreshnessStore(tmp_path / "new.json"), clock=clock)
    assert rx.verify(0x100, tx2.protect(0x100, b"N" * 8)) == b"N" * 8
    # both lost (clock behind as well): rejected, visibly, never accepted as fresh
    clock.t -= 10_000_000
    tx3 = Authenticator(ring(), [0x100], clock=clock)
    res = rx.verify(0x100, tx3.protect(0x100, b"O" * 8))
    assert isinstance(res, Rejected) and res.reason is Reason.REPLAYED


def test_receiver_restart_rejects_replays_from_before_its_last_save(tmp_path: Path) -> None:
    state = tmp_path / "rx.json"
    tx = Authenticator(ring(), [0x100])
    rx = Authenticator(ring(), [0x100], store=FreshnessStore(state), rx_save_every=50)
    frames = [tx.protect(0x100, bytes([i % 256]) * 8) for i in range(120)]
    for f in frames:
        assert not isinstance(rx.verify(0x100, f), Rejected)
    writes = rx.store.writes if rx.store else 0
    assert writes == 2  # every 50 accepted frames
    rx2 = Authenticator(ring(), [0x100], store=FreshnessStore(state))  # kill -9 and restart
    for f in frames[:100]:
        res = rx2.verify(0x100, f)
        assert isinstance(res, Rejected) and res.reason is Reason.REPLAYED
    rx2.verify(0x100, frames[119])
    rx2.close()  # clean stop: exact
    rx3 = Authenticator(ring(), [0x100], store=FreshnessStore(state))
    res = rx3.verify(0x100, frames[119])
    assert isinstance(res, Rejected) and res.reason is Reason.REPLAYED
    assert rx3.verify(0x100, tx.protect(0x100, b"x" * 8)) == b"x" * 8


def test_restarted_sender_alive_counter_at_0_is_not_a_replay(tmp_path: Path) -> None:
    """The E2E alive counter restarts at 0 with its sender; the freshness jump says so, and the
    authenticated codec takes the new counter as the reference instead of rejecting it."""
    codec = Codec.load(CLASSIC_DBC, 4)
    gw = AuthenticatedCodec(codec, Authenticator(ring(), list(codec.rx)))
    state = tmp_path / "dp.json"
    dp = AuthenticatedCodec(codec, Authenticator(ring(), [codec.tau.frame_id], store=FreshnessStore(state)))
    for k in range(7):
        res = gw.decode(dp.encode(codec.tau, {"X": 1000.0 * k, "Y": 0.0, "N": 0.0}, k))
        assert isinstance(res, Decoded) and res.counter == k
    dp2 = AuthenticatedCodec(codec, Authenticator(ring(), [codec.tau.frame_id], store=FreshnessStore(state)))
    for k in range(3):  # restarted: counter 0 again, and 0 1 2 repeat counters seen before
        res = gw.decode(dp2.encode(codec.tau, {"X": 5.0e4, "Y": 0.0, "N": 0.0}, k))
        assert isinstance(res, Decoded) and res.counter == k and res.values["X"] == 5.0e4


def test_authenticated_codec_rejections() -> None:
    codec = Codec.load(CLASSIC_DBC, 4)
    gw = AuthenticatedCodec(codec, Authenticator(ring(), list(codec.rx)))
    dp = AuthenticatedCodec(codec, Authenticator(ring(), [codec.tau.frame_id]))
    good = dp.encode(codec.tau, {"X": 100.0, "Y": 0.0, "N": 0.0}, 3)
    assert good.is_fd and good.bitrate_switch and len(good.data) == 24
    # a classic frame with a valid E2E CRC (the forger of issue 8): refused
    classic = can.Message(arbitration_id=codec.tau.frame_id, data=good.data[:8], is_extended_id=False)
    res = gw.decode(classic)
    assert isinstance(res, Rejected) and res.reason is Reason.WRONG_FORMAT
    assert isinstance(gw.decode(good), Decoded)
    res2 = gw.decode(good)
    assert isinstance(res2, Rejected) and res2.reason is Reason.REPLAYED
    unknown = can.Message(arbitration_id=0x123, data=good.data, is_fd=True, is_extended_id=False)
    res3 = gw.decode(unknown)
    assert isinstance(res3, Rejected) and res3.reason is Reason.UNKNOWN_ID
    err = can.Message(arbitration_id=0x4, is_error_frame=True)
    res4 = gw.decode(err)
    assert isinstance(res4, Rejected) and res4.reason is Reason.ERROR_FRAME
    # an authentic frame whose payload is out of range is still refused by the classic checks
    bad_payload = bytearray(codec.tau.encode({"X": 0.0, "Y": 0.0, "N": 0.0}, 4))
    bad_payload[2:4] = (-32768).to_bytes(2, "little", signed=True)
    bad_payload[0] = crc8_h2f(bytes(bad_payload), codec.tau.data_id)
    f = dp.auth.protect(codec.tau.frame_id, bytes(bad_payload))
    res5 = gw.decode(can.Message(arbitration_id=codec.tau.frame_id, data=f, is_fd=True, is_extended_id=False))
    assert isinstance(res5, Rejected) and res5.reason is Reason.OUT_OF_RANGE


# --- the FD DBC ------------------------------------------------------------------------------------------


def test_fd_dbc_describes_the_secured_frames() -> None:
    text = proto.generate_fd()
    db = cantools.database.load_string(text, database_format="dbc", strict=True)
    classic = cantools.database.load_string(proto.generate(), database_format="dbc", strict=True)
    assert isinstance(db, cantools.database.can.Database) and isinstance(classic, cantools.database.can.Database)
    assert len(db.messages) == len(classic.messages)
    for m in db.messages:
        c = classic.get_message_by_frame_id(m.frame_id)
        assert m.is_fd and m.length == 24 and m.name == c.name
        # one data ID per message (dbc.DATA_IDS) for the MAC and the CRC
        assert m.dbc is not None and m.dbc.attributes["SecOC_DataID"].value == proto.DATA_IDS[m.name]
        assert m.dbc.attributes["E2E_DataID"].value == c.dbc.attributes["E2E_DataID"].value  # type: ignore[union-attr]
        for s in c.signals:  # the authentic PDU is the classic frame, bit for bit
            fs = m.get_signal_by_name(s.name)
            assert (fs.start, fs.length, fs.byte_order, fs.scale) == (s.start, s.length, s.byte_order, s.scale)
    codec = Codec.load(CLASSIC_DBC, 4)
    clock = Clock()
    tx = Authenticator(ring(), [0x100], clock=clock)
    payload = codec.tau.encode({"X": 2000.0, "Y": -40.0, "N": 500.0}, 9)
    frame = tx.protect(0x100, payload)
    vals = db.decode_message(0x100, frame, decode_choices=False, scaling=False)
    assert isinstance(vals, dict)
    assert vals["Tau_KeyID"] == 1 and vals["Tau_Counter"] == 9
    assert vals["Tau_Freshness"] == clock.t & ((1 << 56) - 1)
    assert vals["Tau_MAC"] == int.from_bytes(frame[16:], "big")
    with pytest.raises(ValueError):
        proto.generate_fd(fv_trunc_bits=8)


def test_fd_dbc_is_refused_by_the_classic_codec() -> None:
    """The gateway reads the payload layout from the classic DBC; the FD one is for peers and tools."""
    db = cantools.database.load_string(proto.generate_fd(), database_format="dbc", strict=True)
    assert isinstance(db, cantools.database.can.Database)
    with pytest.raises(DbcError, match="classic 8-byte"):
        Codec(db, 4)


# --- key file --------------------------------------------------------------------------------------------


def keyfile(tmp_path: Path, text: str, mode: int = 0o600, name: str = "keys") -> Path:
    p = tmp_path / name
    p.write_text(text)
    p.chmod(mode)
    return p


def test_key_file_loads(tmp_path: Path) -> None:
    p = keyfile(tmp_path, f"# keys\n\n1 {K1.hex()}   # the old one\n0x02 {K2.hex().upper()} tx\n", 0o400)
    kr = load_keys(p)
    assert kr.keys == {1: K1, 2: K2} and kr.tx_key_id == 2
    assert K1.hex() not in repr(kr)
    assert load_keys(keyfile(tmp_path, f"5 {K1.hex()}\n", name="one")).tx_key_id == 5
    kcv = key_check_value(K2)
    assert len(kcv) == 6 and kcv != key_check_value(K1)
    assert load_keys(p, expect={2: kcv}).tx_key_id == 2


@pytest.mark.parametrize(
    "text, mode, match",
    [
        (f"1 {K1.hex()}\n", 0o644, r"permissions 0644 are too open.*chmod 600"),
        (f"1 {K1.hex()}\n", 0o640, "too open"),
        (f"1 {K1.hex()}\n", 0o604, "too open"),
        (f"1 {K1.hex()[:-1]}\n", 0o600, "line 1: key 1 has 31 hex digits, an AES-128 key needs 32"),
        (f"1 {K1.hex()}00\n", 0o600, "34 hex digits"),
        (f"1 {K1.hex()[:-1]}g\n", 0o600, "not hexadecimal"),
        (f"x {K1.hex()}\n", 0o600, "key ID 'x' is not a number"),
        (f"256 {K1.hex()}\n", 0o600, "outside 0..255"),
        (f"1 {K1.hex()}\n1 {K2.hex()}\n", 0o600, "line 2: key ID 1 given twice"),
        (f"1 {'0' * 32}\n", 0o600, "all zeros"),
        (f"1 {K1.hex()}\n2 {K2.hex()}\n", 0o600, "none marked tx"),
        (f"1 {K1.hex()} tx\n2 {K2.hex()} tx\n", 0o600, "several keys marked tx"),
        (f"1 {K1.hex()} rx\n", 0o600, "expected '<key id> <32 hex digits> \\[tx\\]'"),
        ("# nothing\n", 0o600, "no keys"),
        (K1.hex(), 0o600, "expected"),
    ],
)
def test_key_file_errors_are_one_line(tmp_path: Path, text: str, mode: int, match: str) -> None:
    p = keyfile(tmp_path, text, mode)
    with pytest.raises(KeyFileError, match=match) as e:
        load_keys(p)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(p))


def test_key_file_missing_binary_directory_wrong_key(tmp_path: Path) -> None:
    with pytest.raises(KeyFileError, match="key file not found"):
        load_keys(tmp_path / "nope")
    d = tmp_path / "dir"
    d.mkdir(mode=0o700)
    with pytest.raises(KeyFileError, match="not a regular file"):
        load_keys(d)
    b = tmp_path / "bin"
    b.write_bytes(b"\xff\xfe" + os.urandom(30))
    b.chmod(0o600)
    with pytest.raises(KeyFileError, match="non-ASCII"):
        load_keys(b)
    p = keyfile(tmp_path, f"1 {K1.hex()}\n")
    kcv = key_check_value(K1)
    with pytest.raises(KeyFileError, match=f"key 1 has check value {kcv}, .* expects abcdef: wrong key"):
        load_keys(p, expect={1: "abcdef"})
    with pytest.raises(KeyFileError, match="has no key 3"):
        load_keys(p, expect={3: key_check_value(K1)})


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to chown")
def test_key_file_of_another_user_is_refused(tmp_path: Path) -> None:
    p = keyfile(tmp_path, f"1 {K1.hex()}\n")
    os.chown(p, 65534, 65534)
    with pytest.raises(KeyFileError, match="owned by uid 65534"):
        load_keys(p)


# --- state file ------------------------------------------------------------------------------------------


def test_state_file_errors(tmp_path: Path) -> None:
    p = tmp_path / "fv.json"
    for text, match in [("{", "corrupt"), ('{"version": 2}', "version 2"), ('{"version": 1, "tx": {"0x100": -1}}',
                                                                            "outside 64 bits")]:
        p.write_text(text)
        with pytest.raises(StateFileError, match=match) as e:
            FreshnessStore(p)
        assert "\n" not in str(e.value) and "delete it" in str(e.value)
    s = FreshnessStore(tmp_path / "missing-dir" / "fv.json")
    with pytest.raises(StateFileError, match="cannot write freshness state"):
        s.save()


def test_bench_reports_microseconds() -> None:
    r = secoc.bench(2000, codec=Codec.load(CLASSIC_DBC, 4))
    assert r["frame_len"] == 24
    for k in ("protect_us", "verify_us", "verify_forged_us", "plain_encode_us", "plain_decode_us",
              "auth_encode_us", "auth_decode_us"):
        assert 0 < r[k]["median"] <= r[k]["p99"] <= r[k]["max"]


def test_write_key_file(tmp_path: Path) -> None:
    p = tmp_path / "bus.keys"
    kcv = secoc.write_key_file(p, 3)
    assert p.stat().st_mode & 0o777 == 0o600
    kr = load_keys(p, expect={3: kcv})
    assert kr.tx_key_id == 3 and len(kr.keys[3]) == 16
    with pytest.raises(KeyFileError, match="exists; not overwriting"):
        secoc.write_key_file(p)
    with pytest.raises(KeyFileError, match="cannot create"):
        secoc.write_key_file(tmp_path / "no" / "k")


@settings(max_examples=300, deadline=None)
@given(
    fid=st.sampled_from([0x100, 0x281, 0x180, 0x201, 0x7FF]),
    data=st.binary(max_size=64),
    fd=st.booleans(),
    ext=st.booleans(),
    remote=st.booleans(),
)
def test_authenticated_decode_never_raises(fid: int, data: bytes, fd: bool, ext: bool, remote: bool) -> None:
    codec = classic_codec()
    gw = AuthenticatedCodec(codec, Authenticator(ring(), list(codec.rx)))
    msg = can.Message(arbitration_id=fid, data=data, is_fd=fd, is_extended_id=ext, is_remote_frame=remote and not fd)
    res = gw.decode(msg)
    assert isinstance(res, Rejected)  # random bytes are never authentic


def test_lease_writes_once_per_block(tmp_path: Path) -> None:
    store = FreshnessStore(tmp_path / "fv.json")
    tx = Authenticator(ring(), [0x100, 0x281], store=store, block=1000)
    for _ in range(2500):
        tx.protect(0x100, bytes(8))
    assert store.writes == 3  # start, 1000, 2000
    nxt = tx.tx_freshness(0x100)
    assert nxt is not None and store.tx[0x100] == nxt + 500  # reserved up to start + 3000


def test_maintain_keeps_disk_writes_off_the_hot_path(tmp_path: Path) -> None:
    store = FreshnessStore(tmp_path / "fv.json")
    gw = Authenticator(ring(), [0x100, 0x201, 0x202], store=store, block=100, rx_save_every=40)
    dp = Authenticator(ring(), [0x100])
    gw.start_tx([0x201, 0x202])
    assert store.writes == 1 and set(store.tx) == {0x201, 0x202}
    assert not gw.maintain()
    for cycle in range(1000):
        w = store.writes
        gw.verify(0x100, dp.protect(0x100, bytes(8)))
        gw.protect(0x201, bytes(8))
        gw.protect(0x202, bytes(8))
        assert store.writes == w, f"cycle {cycle}: a write in the hot path"
        gw.maintain()
    assert 30 <= store.writes <= 60  # leases renewed every ~50 cycles, rx saved every ~20 (with them)
    assert store.rx[0x100] >= gw.rx_freshness(0x100) - 20
    assert store.tx[0x201] > gw.tx_freshness(0x201)  # type: ignore[operator]
