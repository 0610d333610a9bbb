"""The error every layer raises for input that makes no sense (a config value, an env name, a
run directory): below `config` and `gym_tasks`, so that both can raise it without importing
each other."""


class ConfigError(ValueError):
    """A config value or combination that makes no sense; the message is one line."""
