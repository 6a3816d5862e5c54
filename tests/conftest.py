"""Shared test setup. MuJoCo picks its GL backend at import, so choose it before any test imports it."""

from avavla.envs.gl import configure_gl_defaults

configure_gl_defaults()
