"""CURVE key files: modes, the zmq certificate format, refusal of readable secrets, a real CURVE link."""

import argparse
import json
import os

import pytest
import zmq
import zmq.auth
from edgepose.cli import fleet_commands
from edgepose.cli.errors import CliError
from edgepose.device.zmq_context import ClosingContext
from edgepose.proto import keys


def run_cli(argv):
    parser = argparse.ArgumentParser(prog="edgepose")
    fleet_commands.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def test_generate_writes_zmq_certificates_with_modes(tmp_path):
    old = os.umask(0o077)  # a strict umask must not leave the public key unreadable
    try:
        public, secret = keys.generate_keypair("cam1", str(tmp_path / "k"))
    finally:
        os.umask(old)
    assert public == str(tmp_path / "k" / "cam1.key") and secret == public + "_secret"
    assert os.stat(public).st_mode & 0o777 == 0o644
    assert os.stat(secret).st_mode & 0o777 == 0o600
    pub_z, none = zmq.auth.load_certificate(public)
    pub_s, sec_s = zmq.auth.load_certificate(secret)
    assert none is None and pub_z == pub_s and len(sec_s) == 40
    assert zmq.curve_public(sec_s) == pub_z
    assert keys.load_secret_key(secret) == (pub_s, sec_s)
    assert keys.load_public_key(public) == pub_z


def test_never_overwrites_and_rejects_bad_names(tmp_path):
    keys.generate_keypair("backend", str(tmp_path))
    before = (tmp_path / "backend.key_secret").read_text()
    with pytest.raises(keys.KeyFileError, match="already exists"):
        keys.generate_keypair("backend", str(tmp_path))
    assert (tmp_path / "backend.key_secret").read_text() == before
    for bad in ("", "../x", ".hidden", "a b"):
        with pytest.raises(keys.KeyFileError, match="not a plain file name"):
            keys.generate_keypair(bad, str(tmp_path))


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644, 0o660])
def test_refuses_secret_readable_by_others(tmp_path, mode):
    _, secret = keys.generate_keypair("cam2", str(tmp_path))
    os.chmod(secret, mode)
    with pytest.raises(keys.KeyFileError, match=f"mode {mode:04o}.*chmod 600"):
        keys.load_secret_key(secret)
    with pytest.raises(CliError, match="chmod 600"):
        run_cli(["keys", "check", secret])


def test_public_file_is_not_a_secret_and_damage_is_named(tmp_path):
    public, secret = keys.generate_keypair("cam3", str(tmp_path))
    os.chmod(public, 0o600)
    with pytest.raises(keys.KeyFileError, match="holds no secret key"):
        keys.load_secret_key(public)
    broken = tmp_path / "broken.key"
    broken.write_text('curve\n    public-key = "tooshort"\n')
    with pytest.raises(keys.KeyFileError, match="not 40 Z85"):
        keys.load_public_key(str(broken))
    with pytest.raises(keys.KeyFileError, match="cannot read"):
        keys.load_public_key(str(tmp_path / "missing.key"))


def test_cli_generate_and_check(tmp_path, capsys):
    assert run_cli(["keys", "generate", "fleet", "--dir", str(tmp_path), "--json"]) == 0
    out = capsys.readouterr().out
    assert '"public_key"' in out and (tmp_path / "fleet.key_secret").exists()
    assert run_cli(["keys", "check", str(tmp_path / "fleet.key_secret")]) == 0
    capsys.readouterr()
    assert run_cli(["keys", "check", str(tmp_path / "fleet.key"), "--json"]) == 0
    checked = json.loads(capsys.readouterr().out)
    assert checked["ok"] and not checked["secret"] and checked["public_key"] in out
    with pytest.raises(CliError, match="already exists"):
        run_cli(["keys", "generate", "fleet", "--dir", str(tmp_path)])


def test_generated_keys_carry_a_real_curve_connection(tmp_path):
    server_pub, server_sec = keys.load_secret_key(keys.generate_keypair("backend", str(tmp_path))[1])
    client_pub, client_sec = keys.load_secret_key(keys.generate_keypair("cam1", str(tmp_path))[1])
    ctx = ClosingContext()
    try:
        rep = ctx.socket(zmq.REP)
        rep.curve_server = True
        rep.curve_secretkey = server_sec
        rep.curve_publickey = server_pub
        port = rep.bind_to_random_port("tcp://127.0.0.1")
        req = ctx.socket(zmq.REQ)
        req.curve_serverkey = keys.load_public_key(str(tmp_path / "backend.key"))
        req.curve_publickey = client_pub
        req.curve_secretkey = client_sec
        req.connect(f"tcp://127.0.0.1:{port}")
        req.send(b"hello")
        assert rep.poll(5000) and rep.recv() == b"hello"
        rep.send(b"ok")
        assert req.poll(5000) and req.recv() == b"ok"
    finally:
        ctx.close()
