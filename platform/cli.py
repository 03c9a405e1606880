"""The recipes' shared entry: a user error is one line on stderr and exit status 2, never a traceback.

A user error is something the person running the command can fix: a config value, a checkpoint, a path, a
permission, a run directory in use. Each prints ``error: <what>: <problem>; <allowed values or the fix>``. Any other
exception is a bug and keeps its traceback. ``TB3NAV_DEBUG=1`` (or Hydra's ``HYDRA_FULL_ERROR=1``) shows the
traceback of a user error too.

Usage (under ``@hydra.main``, so that the error is handled before Hydra's own reporting)::

    @hydra.main(...)
    @user_errors
    def _train(cfg): ...
"""

from __future__ import annotations

import functools
import os
import sys
from typing import Any, Callable, TypeVar

__all__ = ["UserError", "user_errors", "check_overrides", "one_line", "EXIT_USER_ERROR"]

#: Exit status of a command stopped by a user error (argparse's convention for a usage error).
EXIT_USER_ERROR = 2

F = TypeVar("F", bound=Callable[..., Any])


class UserError(Exception):
    """An error the user can fix; the message reads ``<what>: <problem>; <allowed values or the fix>``."""


def one_line(text: str) -> str:
    """``text`` with its line breaks and runs of blanks folded into single spaces."""
    return " ".join(str(text).split())


def _debugging() -> bool:
    return os.environ.get("TB3NAV_DEBUG", "") not in ("", "0") or os.environ.get("HYDRA_FULL_ERROR", "") == "1"


def _message(error: BaseException) -> str | None:
    """The one-line message of a user error, ``None`` for anything else."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    if isinstance(error, (UserError, HydraException, OmegaConfBaseException)):
        return one_line(error) or type(error).__name__
    if isinstance(error, OSError) and error.filename is not None:  # a path: missing, unwritable, a full disk
        return one_line(f"{error.filename}: {error.strerror or error}; check the path, its permissions and free space")
    return None


def user_errors(main: F) -> F:
    """Wrap a recipe's main function: a user error prints one line on stderr and exits with status 2."""

    @functools.wraps(main)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return main(*args, **kwargs)
        except Exception as error:
            message = _message(error)
            if message is None or _debugging():
                raise
            print(f"error: {message}", file=sys.stderr, flush=True)
            sys.exit(EXIT_USER_ERROR)

    return wrapper  # type: ignore[return-value]


def check_overrides(config_name: str, config_module: str | None = "tb3nav.conf", argv: list[str] | None = None) -> None:
    """Compose ``config_name`` with the command line's overrides before ``@hydra.main`` runs, so that an unknown
    group option (``algo=ppo``) or field (``env.beamz=10``) is one line and exit status 2 like every other user
    error, instead of Hydra's multi-line report. Command lines with flags (``-m``, ``--cfg``, ``--help``...) are
    left to Hydra, which also reports anything this check does not recognise."""
    from hydra import compose, initialize, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException, MissingConfigException

    overrides = list(sys.argv[1:] if argv is None else argv)
    if any(arg.startswith("-") for arg in overrides) or _debugging():
        return
    context = (initialize_config_module(config_module=config_module, version_base="1.3") if config_module
               else initialize(config_path=None, version_base="1.3"))
    try:
        with context:
            compose(config_name=config_name, overrides=overrides)
    except MissingConfigException as error:
        _exit_with(_missing_option(error) or one_line(error))
    except HydraException as error:
        _exit_with(_bad_field(error) or one_line(error))
    finally:
        GlobalHydra.instance().clear()


def _missing_option(error: Any) -> str | None:
    group, _, name = (error.missing_cfg_file or "").rpartition("/")
    options = sorted(option for option in error.options or () if not option.endswith("_schema"))
    if not group or not options:
        return None
    return f"{group}: unknown option {name!r}; known options are {', '.join(options)}"


def _bad_field(error: BaseException) -> str | None:
    """``<key>: <OmegaConf's reason>; ...`` for an override OmegaConf refused (an unknown field, a wrong type)."""
    from omegaconf.errors import ConfigAttributeError, ConfigKeyError, ValidationError

    cause = error.__cause__
    key = getattr(cause, "full_key", None)
    if isinstance(cause, (ConfigAttributeError, ConfigKeyError)) and key:
        return f"{key}: no such field; check its name (--cfg job prints every field), or add a new one with +{key}=..."
    if isinstance(cause, ValidationError) and key:
        return f"{key}: {str(cause.msg).splitlines()[0]}; give a value of the field's type (--cfg job prints every field)"
    return None


def _exit_with(message: str) -> None:
    print(f"error: {message}", file=sys.stderr, flush=True)
    sys.exit(EXIT_USER_ERROR)
