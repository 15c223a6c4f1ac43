"""`labd serve`'s start-up checks."""

import pytest

from labd.cli import main


def test_a_non_loopback_bind_without_a_token_refuses_to_start(monkeypatch, capsys) -> None:
    monkeypatch.delenv("LABD_TOKEN", raising=False)
    assert main(["serve", "--host", "0.0.0.0", "--port", "1"]) == 2
    assert "needs a token" in capsys.readouterr().err


def test_an_unknown_profile_is_refused_in_words(monkeypatch, capsys) -> None:
    monkeypatch.setenv("LABD_TOKEN", "x")
    assert main(["serve", "--profile", "no-such-rig", "--port", "1"]) == 2
    err = capsys.readouterr().err
    assert "no-such-rig" in err and "Traceback" not in err


@pytest.mark.parametrize("host", ["127.0.0.1", "::1", "localhost"])
def test_loopback_binds_need_no_token(host: str) -> None:
    from labd.daemon import is_loopback

    assert is_loopback(host)
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4")
