// A Foxglove WebSocket viewer made of Foxglove's own client (@foxglove/ws-protocol) over the `ws`
// package, for tests/test_foxglove.py. It connects (retrying until the server is up), subscribes
// to every channel the server advertises, and when the server closes (or after --seconds) prints
// one JSON object: the advertised channels, and per message its topic, log time, receive time
// and SHA-1 (full text for the topics in --keep).
//
//   node foxglove_client.mjs ws://127.0.0.1:8765 [--seconds 60] [--keep setpoint,scene] [--stall]
//
// --stall: subscribe to everything, then never read from the socket again (a viewer that hangs):
// the server's TCP send buffer fills and its per-viewer backlog drops; it prints nothing useful.
//
// foxglove-sdk 0.30's server accepts only the subprotocol "foxglove.sdk.v1"; this client offers
// its own "foxglove.websocket.v1" first and "foxglove.sdk.v1" as well (without the latter the
// server answers the upgrade with HTTP 400).
import { createHash } from "node:crypto";
import process from "node:process";
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;
const SUBPROTOCOLS = [FoxgloveClient.SUPPORTED_SUBPROTOCOL, "foxglove.sdk.v1"];

const args = process.argv.slice(2);
const url = args[0];
const opt = (name, dflt) => {
  const i = args.indexOf(name);
  return i >= 0 ? args[i + 1] : dflt;
};
const seconds = Number(opt("--seconds", "60"));
const keep = new Set(opt("--keep", "").split(",").filter(Boolean));
const stall = args.includes("--stall");

const t0 = performance.now();
const channels = new Map(); // id -> channel
const subscriptions = new Map(); // subscription id -> channel id
const messages = [];
let serverInfo = null;
let protocol = null;
let opened = false;
let errors = [];
let done = false;
const decoder = new TextDecoder();

function finish(reason) {
  if (done) return;
  done = true;
  const out = {
    reason,
    opened,
    protocol,
    server: serverInfo && { name: serverInfo.name, capabilities: serverInfo.capabilities },
    channels: [...channels.values()].map((c) => ({
      id: c.id,
      topic: c.topic,
      encoding: c.encoding,
      schemaName: c.schemaName,
      schemaEncoding: c.schemaEncoding,
      schema: c.schema,
    })),
    messages,
    errors,
  };
  process.stdout.write(JSON.stringify(out) + "\n", () => process.exit(0));
}

function connect() {
  const ws = new WebSocket(url, SUBPROTOCOLS);
  const client = new FoxgloveClient({ ws });
  client.on("open", () => {
    opened = true;
    protocol = ws.protocol;
  });
  client.on("error", (e) => {
    if (!opened) return; // not up yet: the close handler retries
    errors.push(String(e && e.message ? e.message : e));
  });
  client.on("serverInfo", (info) => {
    serverInfo = info;
  });
  client.on("advertise", (list) => {
    for (const c of list) {
      channels.set(c.id, c);
      subscriptions.set(client.subscribe(c.id), c.id);
    }
    if (stall) {
      // never read again: the server must cope with a viewer whose socket is full
      setTimeout(() => ws._socket && ws._socket.pause(), 200);
    }
  });
  client.on("message", (m) => {
    const c = channels.get(subscriptions.get(m.subscriptionId));
    const bytes = new Uint8Array(m.data.buffer, m.data.byteOffset, m.data.byteLength);
    const rec = {
      topic: c ? c.topic : null,
      log_time: m.timestamp.toString(),
      recv_ms: performance.now() - t0,
      sha1: createHash("sha1").update(bytes).digest("hex"),
    };
    const short = c ? c.topic.split("/").slice(2).join("/") : "";
    if (keep.has(short)) rec.text = decoder.decode(bytes);
    messages.push(rec);
  });
  client.on("close", () => {
    if (!opened && performance.now() - t0 < seconds * 1000) {
      setTimeout(connect, 100); // the server is not listening yet
      return;
    }
    finish("closed");
  });
}

setTimeout(() => finish("timeout"), seconds * 1000);
connect();
