# The zenoh section. Command-line options --mode, --listen, --connect and
# --zenoh-config override it. With config_file (Zenoh's own JSON5, see
# deploy/zenoh/), only the keys written here override the file.
zenoh:
  mode: peer                 # peer | client (client: through a Zenoh router)
  listen: ["tcp/127.0.0.1:7447"]
  connect: []                # e.g. ["tcp/192.0.2.10:7447"] for a fleet router
  multicast: false           # scouting off: endpoints are explicit
  # config_file: /etc/harvestd/zenoh-client-tls.json5
  retry_init_ms: 100         # reconnect back-off (Zenoh's own default starts at 1 s)
  retry_max_ms: 500
