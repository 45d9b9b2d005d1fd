"""The training process's allocator settings (hpinn.runtime)."""

from __future__ import annotations

import ctypes
import sys

import pytest

from hpinn.runtime import keep_freed_memory


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_glibc_takes_the_settings_and_a_second_call_changes_nothing() -> None:
    try:
        ctypes.CDLL(None).gnu_get_libc_version  # noqa: B018
    except AttributeError:
        pytest.skip("not glibc")
    assert keep_freed_memory() is True
    assert keep_freed_memory() is True
