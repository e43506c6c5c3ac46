"""Errors raised for bad user input. Each names the field, the value given and what is allowed."""


class ConfigError(ValueError):
    """A recipe or command-line value is invalid."""


def check(cond: bool, field: str, value, allowed: str) -> None:
    """Raise ConfigError naming `field`, its `value` and the `allowed` range unless `cond` holds."""
    if not cond:
        raise ConfigError(f"{field}={value!r} is invalid: allowed {allowed}")


def check_choice(field: str, value, choices) -> None:
    if value not in choices:
        raise ConfigError(f"{field}={value!r} is invalid: choose one of {', '.join(map(repr, choices))}")
