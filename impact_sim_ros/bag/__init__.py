"""
The MCAP logs of the loop: reading them into our quantities, and writing them.

Three layers, each knowing only the one below it:

- ``scan``: the MCAP container (records, chunks, message indexes, metadata), tolerant of a
  truncated file; the payloads stay undecoded (``scan_log``, ``LogRecords``);
- ``cdr``: the vectorised CDR decoding of the payloads of the loop's stamped float64 messages;
- ``reader``: the log as our quantities, checked against the topic contracts (``read_log``,
  ``RecordedLog``).

Beside them ``writer`` writes logs as the recorder does, with the message definitions of
``msgdefs``.
"""

import importlib

# Public name -> its module. Imported on first use (PEP 562): the recorder imports the writer
# only, which needs neither numpy nor the reader.
_HOMES = {
    'DecodeStats': 'cdr',
    'AppliedSamples': 'reader', 'CommandSamples': 'reader', 'ParameterChange': 'reader',
    'read_log': 'reader', 'RecordedLog': 'reader', 'RecordedParameters': 'reader',
    'StateSamples': 'reader',
    'LogChannel': 'scan', 'LogMetadataRecord': 'scan', 'LogRecords': 'scan', 'scan_log': 'scan',
}
__all__ = sorted(_HOMES, key=str.lower)


def __getattr__(name: str):
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    return getattr(importlib.import_module(f'{__name__}.{home}'), name)


def __dir__():
    return sorted(set(globals()) | set(_HOMES))
