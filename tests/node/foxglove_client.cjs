// Connects to a Foxglove WebSocket server as Foxglove does (@foxglove/ws-protocol), subscribes to the topics
// named on the command line and prints, as JSON, the first message of each: its schema, encoding and size.
// Usage: node foxglove_client.cjs ws://127.0.0.1:PORT TIMEOUT_S TOPIC...   (tests/test_viewer.py)
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [url, timeoutS, ...topics] = process.argv.slice(2);
const got = {};
const channels = {};
// foxglove-sdk's server speaks "foxglove.sdk.v1", the successor of ws-protocol's "foxglove.websocket.v1" with
// the same messages; the Foxglove app offers both, and so does this client.
const subprotocols = [FoxgloveClient.SUPPORTED_SUBPROTOCOL, "foxglove.sdk.v1"];
const client = new FoxgloveClient({ ws: new WebSocket(url, subprotocols) });

function finish(code) {
  process.stdout.write(JSON.stringify({ got, advertised: Object.values(channels).map((c) => c.topic) }) + "\n");
  client.close();
  process.exit(code);
}

client.on("advertise", (advertised) => {
  for (const ch of advertised) {
    channels[ch.id] = ch;
    if (topics.includes(ch.topic)) {
      const sub = client.subscribe(ch.id);
      channels[ch.id].subscription = sub;
    }
  }
});
client.on("message", ({ subscriptionId, data }) => {
  const ch = Object.values(channels).find((c) => c.subscription === subscriptionId);
  if (!ch || got[ch.topic]) return;
  got[ch.topic] = { schemaName: ch.schemaName, encoding: ch.encoding, bytes: data.byteLength };
  if (topics.every((t) => got[t])) finish(0);
});
client.on("error", (err) => { process.stderr.write(`error: ${err}\n`); });
setTimeout(() => finish(1), Number(timeoutS) * 1000);
