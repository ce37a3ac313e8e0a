# The edgepose fleet's own config (/etc/edgepose/fleet.yaml; `edgepose provision` writes one as OUT/fleet/fleet.yaml).
backend:
  # The backend's skeletons socket: each second it publishes there which sensors' frames it took, by config
  # version, and the fleet proves each new sensor config by that receipt (not by the sensor's own socket, which
  # cannot tell a dead or foreign endpoint from the backend). null: no receipts; `fleet status` then says so.
  endpoint: tcp://127.0.0.1:5557
  # The backend's public key; the fleet's fleet.key must be filed in the backend's allowed_keys_dir/consumers/.
  public_key: /var/lib/edgepose-fleet/keys/backend.key
  # No receipt for this long: `fleet status` shows the backend SILENT, with why (nothing listens, key refused).
  receipts_timeout_s: 5.0
