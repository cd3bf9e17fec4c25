"""The one JAX set-up (issue 15/16): jaxnav's XLA:CPU flags and who wins when they clash."""

from __future__ import annotations

import os

from jaxnav.jax_setup import CPU_FLAGS, set_cpu_flags


def _named(flags: str) -> dict[str, str]:
    return dict(f.lstrip("-").split("=", 1) for f in flags.split())


def test_cpu_flags_are_added_once_and_the_users_choice_wins(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_xnnpack=true --xla_force_host_platform_device_count=2")
    first = set_cpu_flags()
    named = _named(first)
    assert named["xla_cpu_use_xnnpack"] == "true"  # named by the user: left alone
    assert named["xla_force_host_platform_device_count"] == "2"
    for k, v in CPU_FLAGS.items():
        if k != "xla_cpu_use_xnnpack":
            assert named[k] == v
    assert set_cpu_flags() == first  # idempotent: nothing named twice
    assert len(first.split()) == len(named)
    monkeypatch.delenv("XLA_FLAGS")
    assert _named(set_cpu_flags()) == CPU_FLAGS


def test_the_tests_run_under_jaxnavs_flags():
    """conftest.py's configure_jax set every flag of CPU_FLAGS (or CI named it)."""
    assert set(CPU_FLAGS) <= set(_named(os.environ.get("XLA_FLAGS", "")))
