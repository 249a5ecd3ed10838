"""The library's error types. A leaf module: it imports nothing from `ddl_jax`.

Every message names the input it is about (a config key, a file or a folder). The
command-line entry points print `error: MESSAGE` on one line and exit with status 2 for
any `DDLError`.
"""


class DDLError(ValueError):
  """Bad input to ddl_jax; the message names the input."""


class ConfigError(DDLError):
  """A configuration value is invalid; the message names the key."""


class CheckpointError(DDLError):
  """A model file or folder is not a readable ddl_jax or original PyTorch model."""


class SequenceError(DDLError):
  """A sequence folder is unusable (missing or corrupt frames, wrong sizes, empty model)."""


class EvalError(DDLError):
  """Bad evaluation input (missing ground truth, unknown method or task)."""
