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

from impact_sim_ros.lazy import lazy_names

# Public name -> its module. Imported on first use (PEP 562): the recorder imports the writer
# only, which needs neither numpy nor the reader.
_HOMES = {
    'DecodeStats': 'cdr',
    'AppliedSamples': 'reader', 'CommandSamples': 'reader', 'ParameterChange': 'reader',
    'read_log': 'reader', 'RecordedLog': 'reader', 'RecordedParameters': 'reader',
    'StateSamples': 'reader',
    'LogChannel': 'scan', 'LogMetadataRecord': 'scan', 'LogRecords': 'scan', 'scan_log': 'scan',
}
__getattr__, __dir__, __all__ = lazy_names(__name__, _HOMES)
