"""
``impact-sim replay``: publish the messages of a recorded MCAP log again, raw, over ROS 2.

Reading, timing, losses, the start and the exit codes are described in
``impact_sim_ros.orchestration.replay``.
"""

import argparse
import math
import signal
import sys

from impact_sim_ros.errors import one_line
from impact_sim_ros.orchestration.replay import (
    DEFAULT_WINDOW, EXCLUDED_TOPICS, replay_log, ReplayOptions, ReplayResult, summary)
from impact_sim_ros.ros.replayer import ACK_TIMEOUT, QUEUE_DEPTH, STALL_TIMEOUT

NAME = 'replay'

DESCRIPTION = """\
Publish the messages of a recorded MCAP log again (raw CDR, each on its topic with the type
its schema names), with their original timing or as fast as possible: a recorded /plant/state
stream can drive a live controller. Replays every topic of the log except /parameter_events
and /rosout, or only those given with --topics. Shows the progress on stderr and a summary on
stdout. Needs the message packages of the log's types (sensor_msgs, geometry_msgs, ...);
ROS_DOMAIN_ID and the other ROS variables apply as usual.

Exit code 0 when every message was published, 1 when a wait timed out or the pacing stalled,
2 for an unusable log or option, 130 on Ctrl-C."""

EPILOG = """\
The primary topic is the first given with --topics, else /plant/state, else the first replayed
topic by name; --wait-for and --pace-topic refer to it. Before the first message the replay
waits for the subscribers (--wait-for) and, with --pace-topic, for a publisher of the answers.

examples:
  impact-sim replay recording.mcap
  impact-sim replay recording.mcap --rate-scale 0.5 --topics /plant/state /controller/command
  impact-sim replay recording.mcap --topics /plant/state --fast \\
      --pace-topic /controller/command"""


# -- options ------------------------------------------------------------------------------

def _rate_scale(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from None
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(
            f'must be a finite number >= 0 (0: as fast as possible), got {text!r}')
    return value


def _count(minimum: int):
    def convert(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'{text!r} is not an integer') from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f'must be an integer >= {minimum}, got {text!r}')
        return value
    convert.__name__ = 'integer'
    return convert


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f'must be a finite number > 0 [s], got {text!r}')
    return value


def _topic(text: str) -> str:
    # ROS 2 topic names: letters, digits, '_' and '/' (a file name has a '.').
    if not (text.startswith('/') and len(text) > 1 and text.replace('/', '').replace(
            '_', 'a').isalnum() and text.isascii() and '//' not in text
            and not text.endswith('/')):
        hint = ('; give LOG.mcap before --topics, which takes every word after it'
                if '.' in text else '')
        raise argparse.ArgumentTypeError(
            f'{text!r} is not a topic name (absolute, e.g. /plant/state){hint}')
    return text


def add_parser(subparsers):
    """Add the ``replay`` sub-parser to ``subparsers`` and return it."""
    parser = subparsers.add_parser(
        NAME, help='publish the messages of a recorded MCAP log again (original timing or '
                   'as fast as possible)',
        description=DESCRIPTION, epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('log', metavar='LOG.mcap', help='the recorded log')
    parser.add_argument(
        '--topics', nargs='+', type=_topic, metavar='TOPIC',
        help='replay only these topics (each must be in the log); the first is the primary '
             f'topic (default: every topic of the log except {", ".join(EXCLUDED_TOPICS)})')
    timing = parser.add_mutually_exclusive_group()
    timing.add_argument(
        '--rate-scale', type=_rate_scale, default=1.0, metavar='X',
        help='speed factor on the log time: the wait between two messages is their log-time '
             'difference divided by X (2: twice as fast); 0 means as fast as possible, as '
             '--fast (default 1)')
    timing.add_argument(
        '--fast', dest='rate_scale', action='store_const', const=0.0,
        help='publish as fast as possible (--rate-scale 0)')
    parser.add_argument(
        '--wait-for', type=_count(0), metavar='N',
        help='before the first message, wait until the primary topic has N matched '
             'subscriptions (default 1 with --fast or --rate-scale 0, else 0)')
    parser.add_argument(
        '--wait-timeout', type=_seconds, metavar='S',
        help='give up (exit code 1) when the subscribers or the --pace-topic publisher are '
             'not there after S seconds (default: wait until Ctrl-C)')
    parser.add_argument(
        '--pace-topic', type=_topic, metavar='TOPIC',
        help='count the messages received on TOPIC (e.g. /controller/command, the answers '
             'of a controller to /plant/state) and publish at most --window messages of the '
             'primary topic ahead of them: as fast as the answering node goes, losing '
             f'nothing; exit code 1 if no answer comes for {STALL_TIMEOUT:g} s')
    parser.add_argument(
        '--window', type=_count(1), metavar='N',
        help=f'with --pace-topic: messages of the primary topic that may be unanswered, at '
             f'most the subscriber queue depth {QUEUE_DEPTH} (default {DEFAULT_WINDOW})')
    return parser


def replay_options(args) -> ReplayOptions:
    """Return the options of the replay that the parsed arguments ``args`` ask for."""
    return ReplayOptions(
        log=args.log, topics=args.topics, rate_scale=args.rate_scale, wait_for=args.wait_for,
        wait_timeout=args.wait_timeout, pace_topic=args.pace_topic, window=args.window)


def run(args) -> int:
    """Carry out ``impact-sim replay`` (see ``impact_sim_ros.orchestration.replay``)."""
    prog = getattr(args, 'handler_prog', None) or f'impact-sim {NAME}'
    options = replay_options(args)
    result = replay_log(options, warn=lambda text: print(
        f'{prog}: warning: {one_line(text)}', file=sys.stderr))
    return _report(result, options, prog)


def _report(result: ReplayResult, options: ReplayOptions, prog: str) -> int:
    """Print how the replay ended and return the exit code."""
    plan = result.plan
    if result.stopped is not None:
        print(f'{prog}: interrupted by {signal.Signals(result.stopped).name} after '
              f'{result.sent} of {len(plan)} messages', file=sys.stderr)
        return 128 + int(result.stopped)
    if result.failure is not None:
        print(f'{prog}: error: {one_line(result.failure)} ({result.sent} of {len(plan)} '
              'messages published)', file=sys.stderr)
        return 1
    for name in result.replayer.unacked:
        print(f'{prog}: warning: {name}: not every subscriber acknowledged every message '
              f'within {ACK_TIMEOUT:g} s', file=sys.stderr)
    print(summary(plan, result.replayer, result.wall, options.rate_scale))
    return 0
