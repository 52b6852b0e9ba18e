"""The shipped Zenoh configuration files (deploy/zenoh/) as `bridge.zenoh_link` loads them.

Copied unchanged next to the ``secrets/`` folder ``make-secrets.sh`` writes (the
``zdir`` fixture), so their relative paths are exercised as shipped: access control on,
scouting off, secrets made absolute, endpoints from the arguments unless the file names
its own, credentials files, and every configuration error a `LinkConfigError`.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from bridge.zenoh_link import (
    LinkConfigError,
    build_config,
    read_credentials,
)

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")


# --------------------------------------------------------------- config files


@pytest.mark.parametrize(
    "name",
    [
        "plant",
        "controller",
        "router",
        "plant-client",
        "controller-client",
        "observer-client",
    ],
)
def test_each_shipped_file_loads_with_acl_on_scouting_off_and_absolute_secrets(
    zdir: Path, name: str
) -> None:
    cfg = build_config(listen=["tcp/127.0.0.1:7447"], config_file=zdir / f"{name}.json5")
    assert cfg.get_json("access_control/enabled") == ("false" if "client" in name else "true")
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert cfg.get_json("scouting/gossip/enabled") == "false"
    for key in ("transport/auth/usrpwd/dictionary_file", "transport/link/tls/root_ca_certificate"):
        value = cfg.get_json(key)
        assert value == "null" or value.startswith(f'"{zdir}/secrets/')


def test_a_file_without_endpoints_takes_the_arguments_one_with_endpoints_keeps_its_own(
    zdir: Path,
) -> None:
    plant = build_config(listen=["tcp/127.0.0.1:7450"], config_file=zdir / "plant.json5")
    assert plant.get_json("mode") == '"peer"'
    assert plant.get_json("listen/endpoints") == '["tcp/127.0.0.1:7450"]'
    client = build_config(listen=["tcp/127.0.0.1:7450"], config_file=zdir / "plant-client.json5")
    assert client.get_json("mode") == '"client"'
    assert client.get_json("listen/endpoints") == "[]"
    assert client.get_json("connect/endpoints") == '["tls/127.0.0.1:7447"]'


def test_credentials_file_sets_user_and_password(zdir: Path) -> None:
    user, password = read_credentials(zdir / "secrets" / "controller.cred")
    assert user == "controller" and len(password) == 32
    assert f"{user}:{password}" in (zdir / "secrets" / "users.txt").read_text().splitlines()
    cfg = build_config(
        connect=["tcp/127.0.0.1:7450"],
        config_file=zdir / "controller.json5",
        credentials_file=zdir / "secrets" / "controller.cred",
    )
    assert cfg.get_json("transport/auth/usrpwd/user") == '"controller"'
    assert cfg.get_json("transport/auth/usrpwd/password") == f'"{password}"'


def test_config_file_errors_are_link_config_errors(zdir: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", no_such_key: 1 }')
    with pytest.raises(LinkConfigError, match="unknown field"):
        build_config(listen=["tcp/127.0.0.1:1"], config_file=bad)
    with pytest.raises(LinkConfigError, match="cannot load"):
        build_config(listen=["tcp/127.0.0.1:1"], config_file=tmp_path / "absent.json5")
    # The shipped file from a folder without secrets/: said at configuration time.
    shutil.copy(zdir / "plant.json5", tmp_path)
    with pytest.raises(LinkConfigError, match=r"dictionary_file names .* not a file"):
        build_config(listen=["tcp/127.0.0.1:1"], config_file=tmp_path / "plant.json5")
    # A file naming no endpoint still needs one for a peer.
    with pytest.raises(LinkConfigError, match="needs a listen or a connect"):
        build_config(config_file=zdir / "plant.json5")
    with pytest.raises(LinkConfigError, match="Zenoh refuses"):
        build_config(listen=["tcp/127.0.0.1:1"], overrides={"transport/no_such_key": 1})
    (tmp_path / "two.cred").write_text("a:b\nc:d\n")
    (tmp_path / "nopw.cred").write_text("controller\n")
    for name in ("two.cred", "nopw.cred"):
        with pytest.raises(LinkConfigError, match="one line 'user:password'"):
            read_credentials(tmp_path / name)
