"""packline: a robotic packaging line as a pure-functional JAX simulation."""

from packline.config import EnvConfig, EnvParams, make_params

__version__ = "0.1.0"
__all__ = ["EnvConfig", "EnvParams", "make_params", "__version__"]
