"""
The errors a user can cause, under one root: ``ImpactSimError``.

A bad parameter, scenario file, log, command line or cluster address raises one of these, with
a message that names the field and the rule it broke. The CLI verbs print it as one line and
exit with 2, and a node prints it and exits with 1 (``impact_sim_ros.ros.support.spin_node``).
Anything else is a bug and stays a traceback. The value errors also derive from ``ValueError``,
so that ``except ValueError`` code keeps working.
"""

__all__ = [
    'AnalysisError', 'BridgeError', 'ClusterError', 'CommandError', 'DefinitionNotFoundError',
    'ImpactSimError', 'IntegrationError', 'LogError', 'LoopError', 'MessageError',
    'ParameterError', 'RecorderError', 'ReplayError', 'RunError', 'SweepError', 'UsageError',
    'one_line',
]


class ImpactSimError(Exception):
    """The root of every error that bad input, rather than a bug, causes."""


class ParameterError(ImpactSimError, ValueError):
    """A parameter, a scenario file's value or an argument breaks its rule."""


class IntegrationError(ImpactSimError, ValueError):
    """
    The integration cannot go on: too many steps for one call, or a non-finite state.

    The values given (parameters, state) are beyond what the integrator can handle. Raised
    before anything is returned, so a caller keeping the state it passed in (as ``Plant.step``
    does) still holds the last good state.
    """


class MessageError(ImpactSimError, ValueError):
    """A message breaks the topic contract (``impact_sim_ros.contract``)."""


class LoopError(ImpactSimError):
    """The closed loop cannot go on as its peers behave (a controller that skips states)."""


class LogError(ImpactSimError, ValueError):
    """The file is no usable log (not MCAP, empty, no /plant/state ...); one-line message."""


class DefinitionNotFoundError(ImpactSimError, LookupError):
    """A message definition (``.msg``) that no ament prefix holds."""


class AnalysisError(ImpactSimError, ValueError):
    """The log cannot be analysed (no usable parameters); the message is one line."""


class RecorderError(ImpactSimError):
    """The recording cannot go on: the file cannot be created or written."""


class BridgeError(ImpactSimError):
    """The Foxglove bridge cannot serve: its host or port cannot be bound (one line)."""


class SweepError(ImpactSimError):
    """A sweep's batch failed for a reason other than its points (one line)."""


class ClusterError(ImpactSimError):
    """The cluster could not be started or reached; the message is one line."""


class CommandError(ImpactSimError):
    """A bad argument value or input/output file of a CLI verb: one line and exit code 2."""


class UsageError(CommandError):
    """An argparse error, raised instead of printing usage and exiting."""

    def __init__(self, prog: str, message: str):
        super().__init__(message)
        self.prog = prog
        self.message = message


class RunError(ImpactSimError):
    """``impact-sim run`` failed after its processes started: one died, a wait timed out."""


class ReplayError(ImpactSimError):
    """``impact-sim replay`` failed after it started: a wait timed out, the pacing stalled."""


def one_line(message) -> str:
    """Return ``message`` as a single line (error texts from YAML or OSError may wrap)."""
    return ' '.join(str(message).split())
