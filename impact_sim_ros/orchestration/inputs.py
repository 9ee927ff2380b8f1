"""
What a user gives the library: output paths, logs, a run folder's name, the ROS domain id.

Each problem with one of them is a ``CommandError`` of one line, never a traceback.
"""

import datetime
import os

from impact_sim_ros.errors import CommandError


def prepare_output(path: str, option: str, suffix: str = None) -> str:
    """
    Check that ``path`` can be written and create its parent directories.

    Called before any long computation, so that a typo in an output path fails at once.

    Parameters
    ----------
    path : str
        Output file.
    option : str
        Option name for messages, e.g. ``'--out'``.
    suffix : str, optional
        Required file name ending, e.g. ``'.png'`` (case-insensitive).

    Returns
    -------
    str
        ``path`` unchanged.

    Raises
    ------
    CommandError
        If the suffix is wrong, the path is a directory, a parent cannot be created or the
        directory is not writable.

    """
    if not path:
        raise CommandError(f'{option}: empty file name')
    if suffix and not path.lower().endswith(suffix):
        raise CommandError(f'{option} {path}: the file name must end in {suffix}')
    if os.path.isdir(path):
        raise CommandError(f'{option} {path}: is a directory')
    directory = os.path.dirname(os.path.abspath(path))
    # makedirs would say 'File exists' for a regular file on the way; name the culprit.
    ancestor = directory
    while not os.path.lexists(ancestor) and os.path.dirname(ancestor) != ancestor:
        ancestor = os.path.dirname(ancestor)
    if os.path.lexists(ancestor) and not os.path.isdir(ancestor):
        raise CommandError(f'{option} {path}: {ancestor} is not a directory')
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError as error:
        reason = error.strerror or str(error)
        raise CommandError(f'{option} {path}: cannot create directory {directory}: '
                           f'{reason}') from None
    if not os.access(directory, os.W_OK | os.X_OK):
        raise CommandError(f'{option} {path}: directory {directory} is not writable')
    return path


def prepare_outputs(outputs) -> None:
    """
    ``prepare_output`` each given output, then check that no two name the same file.

    Parameters
    ----------
    outputs : sequence of (option, path or None, suffix or None)
        The output options in the order the messages name them; a path of None is skipped.

    Raises
    ------
    CommandError
        As ``prepare_output``, or if two options name the same file.

    """
    given = []
    for option, path, suffix in outputs:
        if path is not None:
            given.append((option, prepare_output(path, option, suffix=suffix)))
    for index, (option, path) in enumerate(given):
        for other, other_path in given[index + 1:]:
            if os.path.abspath(path) == os.path.abspath(other_path):
                raise CommandError(f'{option} and {other} name the same file {path}')


def read_log_file(path: str, read):
    """
    Call ``read()`` to read the log at ``path``; unusable input becomes a ``CommandError``.

    A malformed file must end in one line, never a traceback.
    """
    from impact_sim_ros.errors import LogError
    if not os.path.exists(path):
        raise CommandError(f'{path}: no such file')
    if os.path.isdir(path):
        raise CommandError(f'{path}: is a directory (give the .mcap file inside)')
    try:
        return read()
    except LogError as error:
        raise CommandError(error) from None
    except MemoryError:
        raise CommandError(f'{path}: out of memory while reading the log') from None
    except Exception as error:  # noqa: B902 - any failure of a malformed file is one line
        raise CommandError(f'{path}: cannot read the log: {type(error).__name__}: '
                           f'{error}') from None


# The RTPS port mapping (7400 + 250 domain + offsets) leaves 0..MAX_DOMAIN_ID.
MAX_DOMAIN_ID = 232


def check_domain_id() -> None:
    """Reject a ROS_DOMAIN_ID that DDS cannot use (Fast DDS ends the process on it)."""
    text = os.environ.get('ROS_DOMAIN_ID', '').strip()
    if not text:
        return
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or not 0 <= value <= MAX_DOMAIN_ID:
        raise CommandError(f'ROS_DOMAIN_ID={text!r}: must be an integer from 0 to '
                           f'{MAX_DOMAIN_ID}')


def default_run_folder(name: str) -> str:
    """Return a new folder runs/YYYYmmdd-HHMMSS-NAME (with -2, -3, ... if it exists)."""
    stamp = datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
    base = os.path.join('runs', f'{stamp}-{name}')
    folder, number = base, 1
    while os.path.lexists(folder):
        number += 1
        folder = f'{base}-{number}'
    return folder


def check_view_address(host: str, port: int) -> None:
    """
    Check that the live view's WebSocket server can bind ``host``:``port``, before any start.

    The bridge would fail on its own (one line in its log, and the run stops), but only after
    the loop started; a bind tried here first names the option at fault at once. The socket is
    closed at once again (the bridge binds with SO_REUSEADDR, as this check does).

    Raises
    ------
    CommandError
        ``--view-host`` for a name that does not resolve or is no address of this machine,
        ``--view-port`` for a port in use or refused.

    """
    import errno
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as error:
        raise CommandError(f'--view-host {host}: cannot be resolved to an address '
                           f'({getattr(error, "strerror", None) or error}): give a host name '
                           'or an IP address of this machine (e.g. 127.0.0.1, 0.0.0.0)') from None
    family, kind, protocol, _, address = infos[0]
    with socket.socket(family, kind, protocol) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as error:
            reason = error.strerror or str(error)
            if error.errno == errno.EADDRINUSE:
                raise CommandError(f'--view-port {port}: already in use on {host} ({reason}): '
                                   'stop what serves there or choose another port') from None
            if error.errno == errno.EADDRNOTAVAIL:
                raise CommandError(f'--view-host {host}: not an address of this machine '
                                   f'({reason})') from None
            if error.errno == errno.EACCES:
                raise CommandError(f'--view-port {port}: refused ({reason}): ports below 1024 '
                                   'need privileges, choose another') from None
            raise CommandError(f'--view-host {host} --view-port {port}: cannot be bound '
                               f'({reason})') from None
