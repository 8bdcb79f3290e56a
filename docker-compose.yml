# dnpg as containers: one image (Dockerfile), one service per process, differing only in the command.
#
#   docker-compose up --build          # the 3-2-1 scenario, 6 agents; results in the dnpg-run volume
#
# `prepare` writes the run directory (config.toml, run.json) into the shared volume and exits; every
# other service starts after it. Start order among them does not matter: clients retry connecting to
# the router (Zenoh connect retry), and the coordinator starts round 0 only once the envserver's and
# every agent's liveliness token is up. Validated with `docker-compose config -q`, not run here.
version: "3.8"

x-dnpg: &dnpg
  image: dnpg:latest
  build: .
  volumes:
    - dnpg-run:/run/dnpg
  environment:
    DNPG_ZENOH_SHM: "0"        # containers do not share /dev/shm
  depends_on:
    prepare:
      condition: service_completed_successfully
  restart: on-failure          # a client that found no router within its 10 s connect timeout retries

services:
  prepare:
    image: dnpg:latest
    build: .
    volumes:
      - dnpg-run:/run/dnpg
    command: ["prepare", "scenarios/path-3-2-1.toml", "--out", "/run/dnpg", "--router", "tcp/router:7447",
              "--set", "train.rounds=100"]
  router:
    <<: *dnpg
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    restart: "no"
  coordinator:
    <<: *dnpg
    command: ["coordinator", "--connect", "tcp/router:7447", "--run-dir", "/run/dnpg"]
  envserver:
    <<: *dnpg
    command: ["envserver", "--connect", "tcp/router:7447", "--run-dir", "/run/dnpg"]
  agent-1:
    <<: *dnpg
    command: ["agent", "--id", "1", "--connect", "tcp/router:7447", "--run-dir", "/run/dnpg"]
  agent-2:
    <<: *dnpg
    command: ["agent", "--id", "2", "--connect", "tcp/router:7447", "--run-dir", "/run/dnpg"]
  agent-3:
    <<: *dnpg
    command: ["agent", "--id", "3", "--connect", "tcp/router:7447", "--run-dir", "/run/dnpg"]
  agent-4:
    <<: *dnpg
    command: ["agent", "--id", "4", "--connect", "tcp/router:7447", "--run-dir", "/run/dnpg"]
  agent-5:
    <<: *dnpg
    command: ["agent", "--id", "5", "--connect", "tcp/router:7447", "--run-dir", "/run/dnpg"]
  agent-6:
    <<: *dnpg
    command: ["agent", "--id", "6", "--connect", "tcp/router:7447", "--run-dir", "/run/dnpg"]

volumes:
  dnpg-run:
