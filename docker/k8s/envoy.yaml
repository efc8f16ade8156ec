# Envoy in front of the GeoGS pods (geogs.yaml; gRPC and REST share their port): session-affine
# routing by ring hash on the session id, taken from the x-session-id header (CreateSession
# returns it; clients send it on every later gRPC call) or else from a REST path
# /v1/sessions/{id}/…: both hash the same id, so they reach the same pod. Calls naming no
# session (CreateSession, ListSessions) go to any pod. Health is /healthz, not /readyz: a full
# or draining pod must stay in the ring for the sessions it holds (a CreateSession hashed to a
# full pod is refused with RESOURCE_EXHAUSTED and retried by the client; Kubernetes' readiness
# keeps full pods out of plain Service load balancing).
static_resources:
  listeners:
    - name: geogs
      address:
        socket_address: {address: 0.0.0.0, port_value: 50051}
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: geogs
                codec_type: AUTO
                route_config:
                  virtual_hosts:
                    - name: geogs
                      domains: ["*"]
                      routes:
                        - match: {prefix: "/"}
                          route:
                            cluster: geogs
                            timeout: 0s
                            hash_policy:
                              - header: {header_name: x-session-id}
                                terminal: true
                              - header:
                                  header_name: ":path"
                                  regex_rewrite:
                                    pattern: {regex: "^/v1/sessions/([0-9a-f]+).*$"}
                                    substitution: "\\1"
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
  clusters:
    - name: geogs
      type: STRICT_DNS
      lb_policy: RING_HASH
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config:
            http2_protocol_options: {}
      load_assignment:
        cluster_name: geogs
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address: {address: geogs-pods, port_value: 50051}
      health_checks:
        - timeout: 2s
          interval: 5s
          unhealthy_threshold: 1
          healthy_threshold: 1
          http_health_check:
            path: /healthz
