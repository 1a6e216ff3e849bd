"""Where the package folder cannot be written (an installed package, a
read-only checkout), numba's cache moves to the user's cache folder instead
of failing at import."""

from __future__ import annotations

import os

import plant


def test_read_only_package_moves_the_cache_to_the_user_cache(monkeypatch, tmp_path):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(os, "access", lambda path, mode: False)  # nothing writable
    plant._numba_cache_fallback()
    assert os.environ["NUMBA_CACHE_DIR"] == str(tmp_path / "hvsc" / "numba")


def test_writable_package_keeps_numbas_default(monkeypatch):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setattr(os, "access", lambda path, mode: True)
    plant._numba_cache_fallback()
    assert "NUMBA_CACHE_DIR" not in os.environ


def test_an_explicit_cache_folder_wins(monkeypatch, tmp_path):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    plant._numba_cache_fallback()
    assert os.environ["NUMBA_CACHE_DIR"] == str(tmp_path)
