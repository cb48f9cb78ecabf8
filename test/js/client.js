// A Foxglove WebSocket client for the tests and the viewer benchmark, built on Foxglove's own libraries:
// @foxglove/ws-protocol (the protocol), @foxglove/rosmsg + @foxglove/rosmsg2-serialization (ros2msg/CDR,
// as Foxglove decodes ROS 2 data) and protobufjs (protobuf channels from their FileDescriptorSet).
//
//   node client.js URL [--topics /a,/b] [--seconds S] [--until-result N] [--goal X,Y] [--goal-topic T]
//                      [--goal-encoding json|cdr] [--goal-after-topic T] [--latency]
//
// Prints one JSON object per line: {"event": "serverInfo" | "advertise" | "message" | "goalSent" |
// "status" | "summary", ...}.  A message line holds the decoded message of the first few messages of each
// topic and of every /arm/episode_result; the summary line counts messages and decoding failures per topic
// and, with --latency, the state latencies (receipt wall time - ArmState header stamp) in ms.
"use strict";

const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");
const { parse: parseRosMsg } = require("@foxglove/rosmsg");
const { MessageReader, MessageWriter } = require("@foxglove/rosmsg2-serialization");
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");

const args = process.argv.slice(2);
const url = args[0];
function opt(name, dflt) {
  const i = args.indexOf(name);
  return i >= 0 ? args[i + 1] : dflt;
}
const flag = (name) => args.includes(name);
const topics = opt("--topics", "") ? opt("--topics").split(",") : null;
const seconds = parseFloat(opt("--seconds", "10"));
const untilResult = parseInt(opt("--until-result", "0"), 10);
const goal = opt("--goal", "") ? opt("--goal").split(",").map(Number) : null;
const goalTopic = opt("--goal-topic", "/goal");
const goalEncoding = opt("--goal-encoding", "json");
const goalAfterTopic = opt("--goal-after-topic", "/policy/version");
const latency = flag("--latency");
const SHOW_FIRST = 3;

function out(obj) {
  process.stdout.write(JSON.stringify(obj, (k, v) => (typeof v === "bigint" ? Number(v) :
    ArrayBuffer.isView(v) ? Array.from(v) : v)) + "\n");
}

function wallNs() {
  return BigInt(Math.round((performance.timeOrigin + performance.now()) * 1e3)) * 1000n;
}

function makeDecoder(ch) {
  if (ch.encoding === "json") {
    const td = new TextDecoder();
    return (data) => JSON.parse(td.decode(data));
  }
  if (ch.encoding === "cdr" && ch.schemaEncoding === "ros2msg") {
    const reader = new MessageReader(parseRosMsg(ch.schema, { ros2: true }));
    return (data) => reader.readMessage(data);
  }
  if (ch.encoding === "protobuf") {
    const bytes = Buffer.from(ch.schema, "base64");
    const set = descriptor.FileDescriptorSet.decode(bytes);
    const root = protobuf.Root.fromDescriptor(set);
    const type = root.lookupType(ch.schemaName);
    return (data) => type.toObject(type.decode(data), { longs: Number, defaults: false });
  }
  throw new Error(`no decoder for ${ch.encoding}/${ch.schemaEncoding}`);
}

const client = new FoxgloveClient({ ws: new WebSocket(url, ["foxglove.sdk.v1"]) });
const channels = new Map();    // subscription id -> {channel, decode}
const counts = {};
const failures = {};
const latencies = [];
let results = 0;
let goalChannel = null;
let goalSent = false;
let capabilities = [];

function finish(code) {
  const summary = { event: "summary", counts, failures, results };
  if (latency) {
    const s = latencies.slice().sort((a, b) => a - b);
    const q = (p) => (s.length ? s[Math.min(s.length - 1, Math.floor(p * s.length))] : null);
    summary.latency_ms = { n: s.length, p50: q(0.5), p99: q(0.99), max: s.length ? s[s.length - 1] : null };
  }
  out(summary);
  try { client.close(); } catch (e) { /* closing anyway */ }
  process.exit(code);
}

function sendGoal() {
  if (goalSent || !goal || goalChannel === null) return;
  let data;
  if (goalEncoding === "json") {
    data = new TextEncoder().encode(JSON.stringify({
      header: { stamp: { sec: 0, nsec: 0 }, frame_id: "world" }, point: { x: goal[0], y: goal[1], z: 0 } }));
  } else {
    data = goalWriter.writeMessage({ header: { stamp: { sec: 0, nanosec: 0 }, frame_id: "world" },
                                     point: { x: goal[0], y: goal[1], z: 0 } });
  }
  client.sendMessage(goalChannel, data);
  goalSent = true;
  out({ event: "goalSent", topic: goalTopic, encoding: goalEncoding, goal });
}

const POINT_STAMPED_MSG = [
  "std_msgs/Header header", "geometry_msgs/Point point",
  "================================================================================",
  "MSG: std_msgs/Header", "builtin_interfaces/Time stamp", "string frame_id",
  "================================================================================",
  "MSG: builtin_interfaces/Time", "int32 sec", "uint32 nanosec",
  "================================================================================",
  "MSG: geometry_msgs/Point", "float64 x", "float64 y", "float64 z"].join("\n");
const goalWriter = new MessageWriter(parseRosMsg(POINT_STAMPED_MSG, { ros2: true }));

client.on("serverInfo", (info) => {
  capabilities = info.capabilities;
  out({ event: "serverInfo", name: info.name, capabilities: info.capabilities,
        supportedEncodings: info.supportedEncodings });
  if (goal && capabilities.includes("clientPublish")) {
    goalChannel = client.advertise({ topic: goalTopic, encoding: goalEncoding,
                                     schemaName: "geometry_msgs/msg/PointStamped" });
    if (goalAfterTopic === "") setTimeout(sendGoal, 300);
  }
});
client.on("status", (s) => out({ event: "status", level: s.level, message: s.message }));
client.on("advertise", (chs) => {
  for (const ch of chs) {
    out({ event: "advertise", topic: ch.topic, encoding: ch.encoding, schemaName: ch.schemaName,
          schemaEncoding: ch.schemaEncoding });
    if (topics && !topics.includes(ch.topic)) continue;
    let decode;
    try {
      decode = makeDecoder(ch);
    } catch (e) {
      failures[ch.topic] = (failures[ch.topic] || 0) + 1;
      out({ event: "schemaError", topic: ch.topic, error: String(e) });
      continue;
    }
    const id = client.subscribe(ch.id);
    channels.set(id, { channel: ch, decode });
  }
});
client.on("message", (ev) => {
  const entry = channels.get(ev.subscriptionId);
  if (!entry) return;
  const topic = entry.channel.topic;
  const received = wallNs();
  let msg;
  try {
    const d = ev.data;
    msg = entry.decode(new Uint8Array(d.buffer, d.byteOffset, d.byteLength));
  } catch (e) {
    failures[topic] = (failures[topic] || 0) + 1;
    if (failures[topic] <= SHOW_FIRST) out({ event: "decodeError", topic, error: String(e) });
    return;
  }
  counts[topic] = (counts[topic] || 0) + 1;
  if (latency && topic === "/arm/state") {
    const stamp = BigInt(msg.header.stamp.sec) * 1000000000n + BigInt(msg.header.stamp.nanosec);
    latencies.push(Number(received - stamp) / 1e6);
  }
  if (topic === "/arm/episode_result") results += 1;
  if (counts[topic] <= SHOW_FIRST || topic === "/arm/episode_result") {
    out({ event: "message", topic, schemaName: entry.channel.schemaName, logTime: ev.timestamp, message: msg });
  }
  if (topic === goalAfterTopic) sendGoal();
  if (untilResult && results >= untilResult) finish(0);
});
client.on("error", (e) => { out({ event: "error", error: String(e && e.message ? e.message : e) }); });
client.on("close", () => finish(goalSent || !goal ? 0 : 3));

setTimeout(() => finish(untilResult ? 2 : 0), seconds * 1000);
process.on("SIGTERM", () => finish(0));
