// Boots Foxglove Studio's web bundle (@foxglove/studio-base, UMD: its exports land on `self`) the way its own
// web app does, with an in-memory layout store that holds docs/foxglove-layout.json as the layout "facefind"
// (what Layout -> Import from file stores) and in-memory settings. The data source and the layout come from the
// page's URL: ?ds=foxglove-websocket&ds.url=ws://... or ?ds=remote-file&ds.url=http://.../x.mcap, &layoutId=facefind.
"use strict";

// Settings: the defaults, less telemetry, update checks and the open dialog (the page's URL names the source).
const SETTINGS = { "ui.open-dialog-startup": false, "telemetry.telemetryEnabled": false,
                   "telemetry.crashReportingEnabled": false, "updates.enabled": false };

class MemoryAppConfiguration {
  constructor() { this.values = new Map(Object.entries(SETTINGS)); this.listeners = new Map(); }
  get(key) { return this.values.get(key); }
  async set(key, value) {
    this.values.set(key, value);
    for (const cb of this.listeners.get(key) ?? []) cb(value);
  }
  addChangeListener(key, cb) {
    if (!this.listeners.has(key)) this.listeners.set(key, new Set());
    this.listeners.get(key).add(cb);
  }
  removeChangeListener(key, cb) { this.listeners.get(key)?.delete(cb); }
}

class MemoryLayoutStorage {
  constructor() { this.byNamespace = new Map(); }
  ns(namespace) {
    if (!this.byNamespace.has(namespace)) this.byNamespace.set(namespace, new Map());
    return this.byNamespace.get(namespace);
  }
  async list(namespace) { return [...this.ns(namespace).values()]; }
  async get(namespace, id) { return this.ns(namespace).get(id); }
  async put(namespace, layout) { this.ns(namespace).set(layout.id, layout); return layout; }
  async delete(namespace, id) { this.ns(namespace).delete(id); }
  async migrateUnnamespacedLayouts() {}
  async importLayouts() {}
}

async function boot() {
  const studio = self;
  studio.overwriteFetch();
  await studio.waitForFonts();
  await studio.initI18n();
  const data = await (await fetch("/layout.json")).json();
  const layoutStorage = new MemoryLayoutStorage();
  await layoutStorage.put("local", {
    id: "facefind", name: "facefind", permission: "CREATOR_WRITE",
    baseline: { data, savedAt: new Date().toISOString() }, working: undefined, syncInfo: undefined,
  });
  const dataSources = [
    new studio.FoxgloveWebSocketDataSourceFactory(),
    new studio.RemoteDataSourceFactory(),
    new studio.McapLocalDataSourceFactory(),
  ];
  const app = React.createElement(studio.App, {
    deepLinks: [window.location.href], appConfiguration: new MemoryAppConfiguration(), dataSources,
    layoutStorage, extensionLoaders: [], enableGlobalCss: true, enableLaunchPreferenceScreen: false,
  });
  ReactDOM.render(app, document.getElementById("root"));
  window.facefindBooted = true;
}

boot().catch((err) => { window.facefindBootError = String(err && err.stack || err); console.error(err); });
