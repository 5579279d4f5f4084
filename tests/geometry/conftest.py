"""Tiny real diffusers / transformers objects as session fixtures (built in :mod:`tests.hf_tiny`,
no downloads)."""

from __future__ import annotations

import pytest

from tests.hf_tiny import make_tiny_vae, tiny_longcat_edit_pipeline


@pytest.fixture(scope="session")
def tiny_vae():
    return make_tiny_vae()


@pytest.fixture(scope="session")
def vae_factory():
    return make_tiny_vae


@pytest.fixture(scope="session")
def tiny_longcat_edit():
    return tiny_longcat_edit_pipeline()
