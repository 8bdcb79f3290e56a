# dnpg as containers: one image (Dockerfile), one service per process, differing only in the command.
# Authenticated, access-controlled and over TLS, like several hosts (docs/deployment.md): every container
# gets only its own secret (compose secrets, bind-mounted read-only files under /run/secrets/) and its own
# volume for its run directory; config.toml and run.json are the only files they all share.
#
#   make image                                   # or, with a registry: docker build -t dnpg:latest .
#   dnpg prepare scenarios/path-3-2-1.toml --out deploy/run --router tls/router:7447 --tls --set train.rounds=100
#   docker-compose up                            # results: the coordinator's volume (summary.json, metrics.jsonl)
#   docker-compose down -v
#
# Without dnpg on the host, the image prepares the directory: `docker-compose run --rm prepare`.
# DNPG_RUN (default ./deploy/run) is the prepared directory, DNPG_IMAGE (default dnpg:latest) the image.
# Start order does not matter: clients retry the router (and restart on failure), and the coordinator
# starts round 0 only once the envserver's and every agent's liveliness token is up.
version: "3.8"

x-dnpg: &dnpg
  image: ${DNPG_IMAGE:-dnpg:latest}
  environment:
    DNPG_ZENOH_SHM: "0"        # containers do not share /dev/shm
  restart: on-failure          # a client that found no router within its 10 s connect timeout retries

x-config: &config ${DNPG_RUN:-./deploy/run}/config.toml:/run/dnpg/config.toml:ro
x-run: &run ${DNPG_RUN:-./deploy/run}/run.json:/run/dnpg/run.json:ro

services:
  prepare:                     # docker-compose run --rm prepare: writes DNPG_RUN on the host, then exits
    image: ${DNPG_IMAGE:-dnpg:latest}
    profiles: ["prepare"]
    volumes:
      - ${DNPG_RUN:-./deploy/run}:/out
    command: ["prepare", "scenarios/path-3-2-1.toml", "--out", "/out", "--router", "tls/router:7447", "--tls",
              "--set", "train.rounds=100"]
  router:
    <<: *dnpg
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--dictionary", "/run/secrets/router.dictionary",
              "--acl", "/run/secrets/router.acl.json", "--tls", "/run/secrets/router.tls.json"]
    secrets: [router.dictionary, router.acl.json, router.tls.json]
    restart: "no"
  coordinator:
    <<: *dnpg
    command: ["coordinator", "--connect", "tls/router:7447", "--run-dir", "/run/dnpg",
              "--secret", "/run/secrets/coordinator"]
    secrets: [coordinator]
    volumes: [coordinator:/run/dnpg, *config, *run]
  envserver:
    <<: *dnpg
    command: ["envserver", "--connect", "tls/router:7447", "--run-dir", "/run/dnpg",
              "--secret", "/run/secrets/envserver"]
    secrets: [envserver]
    volumes: [envserver:/run/dnpg, *config, *run]
  agent-1:
    <<: *dnpg
    command: ["agent", "--id", "1", "--connect", "tls/router:7447", "--run-dir", "/run/dnpg",
              "--secret", "/run/secrets/agent-1"]
    secrets: [agent-1]
    volumes: [agent-1:/run/dnpg, *config, *run]
  agent-2:
    <<: *dnpg
    command: ["agent", "--id", "2", "--connect", "tls/router:7447", "--run-dir", "/run/dnpg",
              "--secret", "/run/secrets/agent-2"]
    secrets: [agent-2]
    volumes: [agent-2:/run/dnpg, *config, *run]
  agent-3:
    <<: *dnpg
    command: ["agent", "--id", "3", "--connect", "tls/router:7447", "--run-dir", "/run/dnpg",
              "--secret", "/run/secrets/agent-3"]
    secrets: [agent-3]
    volumes: [agent-3:/run/dnpg, *config, *run]
  agent-4:
    <<: *dnpg
    command: ["agent", "--id", "4", "--connect", "tls/router:7447", "--run-dir", "/run/dnpg",
              "--secret", "/run/secrets/agent-4"]
    secrets: [agent-4]
    volumes: [agent-4:/run/dnpg, *config, *run]
  agent-5:
    <<: *dnpg
    command: ["agent", "--id", "5", "--connect", "tls/router:7447", "--run-dir", "/run/dnpg",
              "--secret", "/run/secrets/agent-5"]
    secrets: [agent-5]
    volumes: [agent-5:/run/dnpg, *config, *run]
  agent-6:
    <<: *dnpg
    command: ["agent", "--id", "6", "--connect", "tls/router:7447", "--run-dir", "/run/dnpg",
              "--secret", "/run/secrets/agent-6"]
    secrets: [agent-6]
    volumes: [agent-6:/run/dnpg, *config, *run]

secrets:
  router.dictionary:
    file: ${DNPG_RUN:-./deploy/run}/secrets/router.dictionary
  router.acl.json:
    file: ${DNPG_RUN:-./deploy/run}/secrets/router.acl.json
  router.tls.json:
    file: ${DNPG_RUN:-./deploy/run}/secrets/router.tls.json
  coordinator:
    file: ${DNPG_RUN:-./deploy/run}/secrets/coordinator.secret
  envserver:
    file: ${DNPG_RUN:-./deploy/run}/secrets/envserver.secret
  agent-1:
    file: ${DNPG_RUN:-./deploy/run}/secrets/agent-1.secret
  agent-2:
    file: ${DNPG_RUN:-./deploy/run}/secrets/agent-2.secret
  agent-3:
    file: ${DNPG_RUN:-./deploy/run}/secrets/agent-3.secret
  agent-4:
    file: ${DNPG_RUN:-./deploy/run}/secrets/agent-4.secret
  agent-5:
    file: ${DNPG_RUN:-./deploy/run}/secrets/agent-5.secret
  agent-6:
    file: ${DNPG_RUN:-./deploy/run}/secrets/agent-6.secret

volumes:
  coordinator:
  envserver:
  agent-1:
  agent-2:
  agent-3:
  agent-4:
  agent-5:
  agent-6:
