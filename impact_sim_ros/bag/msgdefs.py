r"""
Complete ROS 2 message definitions in the ``ros2msg`` form that rosbag2 writes into MCAP schemas.

rosbag2 (``rosbag2_cpp::LocalMessageDefinitionSource::get_full_text``, the code behind
rosbag2_storage_mcap's schemas) stores, for a topic type, the text of its ``.msg`` file followed
by every type it depends on, each preceded by a two-line delimiter::

    <text of sensor_msgs/msg/JointState.msg>
    ================================================================================
    MSG: std_msgs/Header
    <text of std_msgs/msg/Header.msg>
    ================================================================================
    MSG: builtin_interfaces/Time
    <text of builtin_interfaces/msg/Time.msg>

``full_definition`` rebuilds that text byte for byte from the installed ``.msg`` files:

- The field types of a ``.msg`` text are the first word of each line (regular expression
  ``(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+``, the one rosbag2 uses); the primitive
  types (bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64
  string) are left out, a name without a package gets the package of the file it is in. Each
  file's dependencies are visited in sorted order (rosbag2 keeps them in a ``std::set``).
- Dependencies are expanded depth first; every dependency appears once, at its first visit (the
  root type itself is not marked as seen). ``builtin_interfaces/Time`` and ``Duration`` are
  ordinary dependencies.
- Each delimiter is preceded by ``'\n'`` and names the dependency as it is spelled in the field
  (``std_msgs/Header``, not ``std_msgs/msg/Header``). File texts are kept verbatim, so a file
  that ends in a newline gives an empty line before the next delimiter.
- A package's files are found as ament does: the first prefix of ``AMENT_PREFIX_PATH`` holding
  ``share/ament_index/resource_index/rosidl_interfaces/<package>`` supplies the relative path
  (the first listed path whose file name is ``<Type>.msg``); without an index entry
  ``share/<package>/msg/<Type>.msg`` is tried.
"""

import os
import re
import sys
from typing import Dict, Iterable, List, Optional, Sequence, Set, Tuple

from impact_sim_ros.errors import DefinitionNotFoundError, ParameterError

DELIMITER = '=' * 80 + '\n'
PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16', 'int32',
    'uint32', 'int64', 'uint64', 'string'})
# rosbag2's ROSBAG2_CPP_LOCAL_MESSAGE_DEFINITION_SOURCE_MAX_RECURSION_DEPTH.
MAX_RECURSION_DEPTH = 50

_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+', re.ASCII)
_TYPE_NAME = re.compile(
    r'^([a-zA-Z0-9_]+)(?:/[a-zA-Z0-9_]+)*/(?:msg/|srv/)?([a-zA-Z0-9_]+)$', re.ASCII)


def default_search_paths() -> List[str]:
    """
    Return the prefixes of ``AMENT_PREFIX_PATH`` in order.

    When the variable is unset (not when it is empty), the interpreter's own prefix is used if
    it holds an ament index, as in a venv with the ROS 2 message wheels installed.
    """
    value = os.environ.get('AMENT_PREFIX_PATH')
    if value is None:
        index = os.path.join(sys.prefix, 'share', 'ament_index')
        return [sys.prefix] if os.path.isdir(index) else []
    return [path for path in value.split(os.pathsep) if path]


def split_type_name(type_name: str) -> Tuple[str, str]:
    """
    Return ``(package, type)`` of ``pkg/Type`` or ``pkg/msg/Type``.

    Raises
    ------
    ValueError
        If the name is not of that form (rosbag2's ``TypenameNotUnderstoodError``).

    """
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise ParameterError(f'message type {type_name!r} is not of the form pkg/msg/Type')
    return match.group(1), match.group(2)


def field_dependencies(text: str, package: str) -> List[str]:
    """
    Return the non-primitive field types of a ``.msg`` text, sorted, as rosbag2 spells them.

    Parameters
    ----------
    text : str
        Contents of a ``.msg`` file.
    package : str
        Package of that file, prepended to type names without one.

    Returns
    -------
    list of str
        Unique names in sorted (byte) order, e.g. ``['builtin_interfaces/Time']``.

    """
    dependencies: Set[str] = set()
    for match in _FIELD_TYPE.finditer(text):
        name = match.group(1)
        if name in PRIMITIVE_TYPES:
            continue
        dependencies.add(name if '/' in name else f'{package}/{name}')
    return sorted(dependencies)


def _share_dirs(path: str) -> List[str]:
    """Return the share directories of a search path: a prefix (with ``share/``) or a share dir."""
    share = os.path.join(path, 'share')
    return [share] if os.path.isdir(share) else [path]


def find_msg_file(type_name: str, search_paths: Optional[Sequence[str]] = None) -> str:
    """
    Return the path of the ``.msg`` file of ``type_name``.

    Parameters
    ----------
    type_name : str
        ``pkg/Type`` or ``pkg/msg/Type``.
    search_paths : sequence of str, optional
        Install prefixes (like the entries of ``AMENT_PREFIX_PATH``) or ``share`` directories,
        searched in order; default ``default_search_paths()``.

    Raises
    ------
    DefinitionNotFoundError
        If no search path holds the file.
    ValueError
        If ``type_name`` is malformed.

    """
    package, name = split_type_name(type_name)
    file_name = f'{name}.msg'
    paths = default_search_paths() if search_paths is None else list(search_paths)
    shares = [share for path in paths for share in _share_dirs(path)]
    for share in shares:
        index = os.path.join(share, 'ament_index', 'resource_index', 'rosidl_interfaces',
                             package)
        if not os.path.isfile(index):
            continue
        with open(index, encoding='utf-8') as stream:
            lines = [line for line in stream.read().split('\n') if line]
        for line in lines:
            if os.path.basename(line) == file_name:
                candidate = os.path.join(share, package, line)
                if os.path.isfile(candidate):
                    return candidate
                break
        # ament stops at the first prefix that registers the package.
        break
    for share in shares:
        candidate = os.path.join(share, package, 'msg', file_name)
        if os.path.isfile(candidate):
            return candidate
    where = os.pathsep.join(paths) if paths else '(no search path: AMENT_PREFIX_PATH is unset)'
    raise DefinitionNotFoundError(f'no .msg file for {type_name} in {where}')


def _read_text(path: str) -> str:
    with open(path, 'rb') as stream:
        return stream.read().decode('utf-8')


def full_definition(type_name: str, search_paths: Optional[Iterable[str]] = None) -> str:
    """
    Return rosbag2's complete ``ros2msg`` definition of ``type_name`` (see the module docstring).

    Parameters
    ----------
    type_name : str
        Topic type, e.g. ``'sensor_msgs/msg/JointState'``.
    search_paths : iterable of str, optional
        Install prefixes or ``share`` directories; default the ``AMENT_PREFIX_PATH`` prefixes.

    Returns
    -------
    str
        The concatenated definition, the schema data of an MCAP written by ``ros2 bag record``.

    Raises
    ------
    DefinitionNotFoundError
        If the type or one of its dependencies has no ``.msg`` file.
    ValueError
        If a type name is malformed or the dependencies nest deeper than rosbag2 allows.

    """
    paths = None if search_paths is None else list(search_paths)
    cache: Dict[str, Tuple[str, List[str]]] = {}
    seen: Set[str] = set()

    def load(name: str) -> Tuple[str, List[str]]:
        if name not in cache:
            text = _read_text(find_msg_file(name, paths))
            cache[name] = (text, field_dependencies(text, split_type_name(name)[0]))
        return cache[name]

    def expand(name: str, depth: int) -> str:
        if depth <= 0:
            raise ValueError(f'reached max recursion depth resolving definition of {type_name}')
        text, dependencies = load(name)
        parts = [text]
        for dependency in dependencies:
            if dependency in seen:
                continue
            seen.add(dependency)
            parts.append(f'\n{DELIMITER}MSG: {dependency}\n')
            parts.append(expand(dependency, depth - 1))
        return ''.join(parts)

    return expand(type_name, MAX_RECURSION_DEPTH)
