import jax
import pytest

# Catch a reused PRNG key anywhere in the suite (STYLE.md: no hidden RNG).
jax.config.update("jax_debug_key_reuse", True)


@pytest.fixture(autouse=True)
def _clear_chex_trace_counter():
    import chex

    chex.clear_trace_counter()
    yield
