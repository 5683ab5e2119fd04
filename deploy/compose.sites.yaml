# Two sites joined by the router, on top of compose.yaml: the shape of a deployment across
# machines, on one host.  Site A holds agents 0 and 1, site B agents 2, 3 and the monitor; the
# router is attached to both, so every message between the sites crosses it.
#   docker compose -f deploy/compose.yaml -f deploy/compose.sites.yaml up
# On real machines each site is a machine (or a LAN) and the router's host is reachable from both:
# deploy/README.md, "Two sites joined by a router".

services:
  router:
    networks: [site-a, site-b]
  agent-0:
    networks: [site-a]
  agent-1:
    networks: [site-a]
  agent-2:
    networks: [site-b]
  agent-3:
    networks: [site-b]
  monitor:
    networks: [site-b]

networks:
  # podman (netavark): `isolate` drops traffic between the two bridges, as Docker does between
  # user-defined bridge networks by default
  site-a:
    driver_opts:
      isolate: "true"
  site-b:
    driver_opts:
      isolate: "true"
