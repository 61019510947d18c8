"""The harvestd process: config, Zenoh bus, capture/process loop, arm client and CLI."""
