"""Key files and the challenge-response verifier."""

from __future__ import annotations

import pytest

from bridge import PROTOCOL_VERSION, Authenticator, KeyStore, auth_response, generate_key
from tests.bridge.bridge_support import DEVICE, KEY, KEYS


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_key_store_saves_and_loads_hex_keys(tmp_path, suffix):
    store = KeyStore({"pi-01": generate_key(), "robot arm": generate_key()})
    path = tmp_path / f"keys{suffix}"
    store.save(path)
    assert store["pi-01"].hex() in path.read_text()
    loaded = KeyStore.load(path)
    assert dict(loaded) == dict(store)


def test_key_store_reads_hand_written_toml(tmp_path):
    path = tmp_path / "keys.toml"
    path.write_text('[devices]\npi-07 = "' + "ab" * 16 + '"\n')
    path.chmod(0o600)  # a key store others may read is refused (tests/bridge/test_secure_files.py)
    assert KeyStore.load(path)["pi-07"] == b"\xab" * 16


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{"devices": {"pi": "zz"}}', "key for device 'pi' is not hex"),
        ('{"devices": {"pi": "abcd"}}', "2 bytes, shorter than minimum 16"),
        ('{"pi": "abcd"}', "no 'devices' table"),
    ],
)
def test_key_store_rejects_bad_files(tmp_path, text, message):
    path = tmp_path / "keys.json"
    path.write_text(text)
    path.chmod(0o600)
    with pytest.raises(ValueError, match=message):
        KeyStore.load(path)


def test_response_binds_nonce_device_and_version():
    nonce = b"n" * 32
    base = auth_response(KEY, nonce, DEVICE, 1)
    assert len(base) == 32
    assert base != auth_response(KEY, b"m" * 32, DEVICE, 1)
    assert base != auth_response(KEY, nonce, "pi-02", 1)
    assert base != auth_response(KEY, nonce, DEVICE, 2)
    assert base != auth_response(b"x" * 32, nonce, DEVICE, 1)


def answer(nonce: bytes, key: bytes = KEY) -> bytes:
    return auth_response(key, nonce, DEVICE, PROTOCOL_VERSION)


def test_correct_response_verifies_once():
    auth = Authenticator(KEYS)
    nonce = auth.challenge(DEVICE, PROTOCOL_VERSION)
    assert auth.verify(nonce, DEVICE, PROTOCOL_VERSION, answer(nonce))
    assert not auth.verify(nonce, DEVICE, PROTOCOL_VERSION, answer(nonce)), "nonce reused"
    assert auth.pending == 0


def test_nonces_are_fresh():
    auth = Authenticator(KEYS)
    nonces = {auth.challenge(DEVICE, PROTOCOL_VERSION) for _ in range(50)}
    assert len(nonces) == 50 and all(len(n) == 32 for n in nonces)


def test_wrong_key_fails_and_consumes_the_nonce():
    auth = Authenticator(KEYS)
    nonce = auth.challenge(DEVICE, PROTOCOL_VERSION)
    assert not auth.verify(nonce, DEVICE, PROTOCOL_VERSION, answer(nonce, b"w" * 32))
    assert not auth.verify(nonce, DEVICE, PROTOCOL_VERSION, answer(nonce))


def test_unknown_device_and_mismatched_binding_fail():
    auth = Authenticator(KEYS)
    nonce = auth.challenge("nobody", PROTOCOL_VERSION)
    assert not auth.verify(nonce, "nobody", PROTOCOL_VERSION, answer(nonce))
    nonce = auth.challenge("pi-02", PROTOCOL_VERSION)
    assert not auth.verify(nonce, DEVICE, PROTOCOL_VERSION, answer(nonce))


def test_expired_and_evicted_challenges_fail():
    expired = Authenticator(KEYS, challenge_ttl=-1.0)
    nonce = expired.challenge(DEVICE, PROTOCOL_VERSION)
    assert not expired.verify(nonce, DEVICE, PROTOCOL_VERSION, answer(nonce))
    bounded = Authenticator(KEYS, max_pending=2)
    oldest = bounded.challenge(DEVICE, PROTOCOL_VERSION)
    bounded.challenge(DEVICE, PROTOCOL_VERSION)
    newest = bounded.challenge(DEVICE, PROTOCOL_VERSION)
    assert bounded.pending == 2
    assert not bounded.verify(oldest, DEVICE, PROTOCOL_VERSION, answer(oldest))
    assert bounded.verify(newest, DEVICE, PROTOCOL_VERSION, answer(newest))
