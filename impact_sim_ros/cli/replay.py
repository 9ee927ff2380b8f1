"""
``impact-sim replay``: publish the messages of a recorded MCAP log again, raw, over ROS 2.

Reading, timing, losses, the start and the exit codes are described in
``impact_sim_ros.orchestration.replay``.
"""

import argparse
import math
import signal
import sys

from impact_sim_ros.errors import CommandError, one_line, ReplayError
from impact_sim_ros.orchestration.inputs import check_domain_id
from impact_sim_ros.orchestration.replay import (
    DEFAULT_WINDOW, EXCLUDED_TOPICS, load_plan, Progress, Stopped, summary)
from impact_sim_ros.ros.replayer import ACK_TIMEOUT, QUEUE_DEPTH, STALL_TIMEOUT
from impact_sim_ros.signals import StopSignals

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


def run(args) -> int:
    """Carry out ``impact-sim replay`` (see the module docstring) and return the exit code."""
    prog = getattr(args, 'handler_prog', None) or f'impact-sim {NAME}'
    scale = args.rate_scale
    wait_for = args.wait_for if args.wait_for is not None else (1 if scale == 0.0 else 0)
    if args.window is not None and args.pace_topic is None:
        raise CommandError('--window needs --pace-topic')
    window = args.window if args.window is not None else DEFAULT_WINDOW
    if window > QUEUE_DEPTH:
        raise CommandError(f'--window {window}: at most the queue depth {QUEUE_DEPTH}')
    if args.topics is not None and args.pace_topic in args.topics:
        raise CommandError(f'--pace-topic {args.pace_topic}: is replayed too (--topics)')
    check_domain_id()
    from impact_sim_ros.ros.messages import message_class
    plan = load_plan(args.log, args.topics, resolve=message_class)
    if args.pace_topic is not None and args.pace_topic in [t.name for t in plan.topics]:
        raise CommandError(f'--pace-topic {args.pace_topic}: is replayed too; name the '
                           'replayed topics with --topics')
    for warning in plan.warnings:
        print(f'{prog}: warning: {one_line(warning)}', file=sys.stderr)
    topics = ', '.join(topic.name for topic in plan.topics)
    timing = ('as fast as possible' if scale == 0.0
              else f'at {scale:g} x the log timing ({plan.span_ns / 1e9 / scale:.3g} s)')
    print(f'replaying:      {len(plan)} messages on {topics} from {plan.path}, {timing}',
          file=sys.stderr, flush=True)

    failure = None
    stopped = None
    wall = None
    replayer = None
    progress = None
    with StopSignals(raise_as=Stopped):
        try:
            import rclpy
            from rclpy.signals import SignalHandlerOptions

            context = rclpy.Context()
            try:
                rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
            except Exception as error:  # rclpy's RCLError, e.g. a bad ROS environment variable
                raise CommandError(f'cannot initialize ROS: {one_line(error)}') from None
            from impact_sim_ros.ros.replayer import Replayer

            try:
                replayer = Replayer(context, plan, args.pace_topic, window)
                waited = replayer.wait_until_ready(wait_for, args.wait_timeout, sys.stderr)
                others = replayer.other_publishers()
                if others:
                    print(f'{prog}: warning: other nodes publish on {", ".join(others)}: '
                          'subscribers get both streams', file=sys.stderr)
                print(f'started:        after {waited:.2f} s; '
                      f'{replayer.publishers[0].get_subscription_count()} subscriber(s) on '
                      f'{plan.primary.name}', file=sys.stderr, flush=True)
                progress = Progress(plan)
                wall = replayer.publish_all(scale, progress)
                progress.update(replayer.sent, force=True)
                replayer.flush()
            except ReplayError as error:
                failure = str(error)
            finally:
                if progress is not None:
                    progress.end()
                if replayer is not None:
                    replayer.destroy()
                rclpy.try_shutdown(context=context)
        except Stopped as stop:
            stopped = stop.number
            if progress is not None:
                progress.end()
    if stopped is not None:
        sent = replayer.sent if replayer is not None else 0
        print(f'{prog}: interrupted by {signal.Signals(stopped).name} after {sent} of '
              f'{len(plan)} messages', file=sys.stderr)
        return 128 + int(stopped)
    if failure is not None:
        sent = replayer.sent if replayer is not None else 0
        print(f'{prog}: error: {one_line(failure)} ({sent} of {len(plan)} messages '
              'published)', file=sys.stderr)
        return 1
    for name in replayer.unacked:
        print(f'{prog}: warning: {name}: not every subscriber acknowledged every message '
              f'within {ACK_TIMEOUT:g} s', file=sys.stderr)
    print(summary(plan, replayer, wall, scale))
    return 0
