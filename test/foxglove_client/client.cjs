#!/usr/bin/env node
// A Foxglove WebSocket protocol client for the tests (test/foxglove_client.py drives it).
//
// Usage: node client.cjs URL [--count-only]
// It connects with @foxglove/ws-protocol's FoxgloveClient over the `ws` package, offering both
// names of protocol v1: foxglove-sdk's server accepts only `foxglove.sdk.v1`, and this client
// library speaks `foxglove.websocket.v1` (the same protocol). Not `foxglove.sdk.v1.1`: client
// 0.8 cannot read its advertise format.
//
// Commands, one JSON object a line on stdin:
//   {"op": "subscribe", "channel": ID}        -> {"event": "subscribed", "channel", "subscription"}
//   {"op": "unsubscribe", "subscription": ID} -> {"event": "unsubscribed", "subscription"}
//   {"op": "send_text", "text": "..."}        a raw text frame (e.g. malformed JSON)
//   {"op": "send_binary", "hex": "..."}       a raw binary frame
//   {"op": "close"}                           a clean close (close frame), then exit
//   {"op": "drop"}                            the TCP connection cut without a close frame
//   {"op": "stats"}                           -> {"event": "stats", "messages": {ID: count}}
// With --count-only the messages are counted per subscription, not written out (a viewer's
// load without the cost of passing every message on, for the benchmark).
// Events, one JSON object a line on stdout: open (with the protocol the server chose),
// serverInfo, advertise (the channels with their schemas), unadvertise, status, message
// (channel, subscription, logTime in ns as a string, data in base64), close, error.

'use strict';

const readline = require('readline');
const WebSocket = require('ws');
const { FoxgloveClient } = require('@foxglove/ws-protocol');

const SUBPROTOCOLS = ['foxglove.sdk.v1', FoxgloveClient.SUPPORTED_SUBPROTOCOL];

function emit(event) {
  process.stdout.write(JSON.stringify(event) + '\n');
}

const url = process.argv[2];
const countOnly = process.argv.includes('--count-only');
const counts = {};
if (!url) {
  process.stderr.write('usage: node client.cjs URL\n');
  process.exit(2);
}

const ws = new WebSocket(url, SUBPROTOCOLS);
const client = new FoxgloveClient({ ws });
const channels = new Map();

// Commands wait for the connection: a frame cannot be sent before it is open.
let pending = [];
client.on('open', () => {
  emit({ event: 'open', protocol: ws.protocol });
  const waiting = pending;
  pending = null;
  waiting.forEach(run);
});
client.on('error', (error) => emit({ event: 'error', message: String(error && error.message) }));
client.on('close', (event) => {
  emit({ event: 'stats', messages: counts });
  emit({ event: 'close', code: event.code, reason: String(event.reason || '') });
  process.exit(0);
});
client.on('serverInfo', (info) => emit({ event: 'serverInfo', info }));
client.on('status', (status) => emit({ event: 'status', status }));
client.on('advertise', (advertised) => {
  for (const channel of advertised) {
    channels.set(channel.id, channel);
  }
  emit({ event: 'advertise', channels: advertised });
});
client.on('unadvertise', (ids) => {
  for (const id of ids) {
    channels.delete(id);
  }
  emit({ event: 'unadvertise', channels: ids });
});
client.on('message', ({ subscriptionId, timestamp, data }) => {
  counts[subscriptionId] = (counts[subscriptionId] || 0) + 1;
  if (countOnly) {
    return;
  }
  const bytes = Buffer.from(data.buffer, data.byteOffset, data.byteLength);
  emit({ event: 'message', subscription: subscriptionId, logTime: timestamp.toString(),
         data: bytes.toString('base64') });
});

function run(line) {
  let command;
  try {
    command = JSON.parse(line);
  } catch (error) {
    emit({ event: 'error', message: `bad command: ${line}` });
    return;
  }
  switch (command.op) {
    case 'subscribe': {
      const subscription = client.subscribe(command.channel);
      emit({ event: 'subscribed', channel: command.channel, subscription });
      break;
    }
    case 'unsubscribe':
      client.unsubscribe(command.subscription);
      emit({ event: 'unsubscribed', subscription: command.subscription });
      break;
    case 'send_text':
      ws.send(command.text);
      break;
    case 'send_binary':
      ws.send(Buffer.from(command.hex, 'hex'));
      break;
    case 'close':
      client.close();
      break;
    case 'drop':
      ws.terminate();
      break;
    case 'stats':
      emit({ event: 'stats', messages: counts });
      break;
    default:
      emit({ event: 'error', message: `unknown op: ${command.op}` });
  }
}

const input = readline.createInterface({ input: process.stdin });
input.on('line', (line) => {
  if (!line.trim()) {
    return;
  }
  if (pending !== null) {
    pending.push(line);
  } else {
    run(line);
  }
});
// The driver is gone: leave without a close frame, as a killed viewer would.
input.on('close', () => ws.terminate());
