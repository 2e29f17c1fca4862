"""svla_jax.compile_cache: which directory the entry points' persistent compilation cache uses."""
import jax
import pytest

from svla_jax import compile_cache


@pytest.fixture
def unset_cache_dir(monkeypatch):
    """JAX's cache directory unset for the test (conftest.py sets one for the session), then restored."""
    saved = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.delenv("SVLA_COMPILE_CACHE", raising=False)
    yield
    jax.config.update("jax_compilation_cache_dir", saved)


def test_a_directory_jax_already_has_is_kept(tmp_path, monkeypatch):
    saved = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path / "mine"))
        monkeypatch.setenv("SVLA_COMPILE_CACHE", str(tmp_path / "other"))
        assert compile_cache.enable() == str(tmp_path / "mine") == jax.config.jax_compilation_cache_dir
    finally:
        jax.config.update("jax_compilation_cache_dir", saved)


def test_the_environment_variable_names_the_directory_or_turns_it_off(unset_cache_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("SVLA_COMPILE_CACHE", "off")
    assert compile_cache.enable() is None and not jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("SVLA_COMPILE_CACHE", str(tmp_path / "xla"))
    assert compile_cache.enable() == str(tmp_path / "xla") == jax.config.jax_compilation_cache_dir


def test_the_default_is_under_the_home_cache(unset_cache_dir):
    assert compile_cache.enable() == str(compile_cache.DEFAULT_DIR) == jax.config.jax_compilation_cache_dir
    assert compile_cache.DEFAULT_DIR.parts[-3:] == (".cache", "svla_jax", "xla")
