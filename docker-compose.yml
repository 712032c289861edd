# Written by `formation compose paper --out runs/compose --clock real -o docker-compose.yml`; regenerate it rather than edit it.
# Build the image first: `formation image`. Then: docker-compose up (or docker compose up);
# every container leaves once the orchestrator has written the results to the volume.
# The panel: docker-compose run --rm panel status (or any panel command; none: the live panel).
# Faults on the containers' network: formation panel --backend docker --project <compose project>,
# on the host.
services:
  orchestrator:
    image: "zenoh-formation:latest"
    command: ["run", "paper", "--spawn", "none", "--listen", "tcp/0.0.0.0:7447", "--out", "/results", "--namespace", "formation", "--clock", "real", "--no-gossip", "--log-file", "/results/logs/orchestrator.log"]
    networks: ["formation"]
    volumes: ["./runs/compose:/results"]
  world:
    image: "zenoh-formation:latest"
    command: ["world", "--connect", "tcp/orchestrator:7447", "--listen", "tcp/0.0.0.0:7447", "--namespace", "formation", "--clock", "real", "--no-gossip", "--log-file", "/results/logs/world.log"]
    networks: ["formation"]
    volumes: ["./runs/compose:/results"]
    depends_on: ["orchestrator"]
  robot-1:
    image: "zenoh-formation:latest"
    command: ["agent", "--id", "1", "--connect", "tcp/orchestrator:7447", "--connect", "tcp/world:7447", "--listen", "tcp/0.0.0.0:7447", "--namespace", "formation", "--clock", "real", "--no-gossip", "--log-file", "/results/logs/agent_1.log"]
    networks: ["formation"]
    volumes: ["./runs/compose:/results"]
    depends_on: ["orchestrator"]
  robot-2:
    image: "zenoh-formation:latest"
    command: ["agent", "--id", "2", "--connect", "tcp/orchestrator:7447", "--connect", "tcp/world:7447", "--connect", "tcp/robot-1:7447", "--listen", "tcp/0.0.0.0:7447", "--namespace", "formation", "--clock", "real", "--no-gossip", "--log-file", "/results/logs/agent_2.log"]
    networks: ["formation"]
    volumes: ["./runs/compose:/results"]
    depends_on: ["orchestrator"]
  robot-3:
    image: "zenoh-formation:latest"
    command: ["agent", "--id", "3", "--connect", "tcp/orchestrator:7447", "--connect", "tcp/world:7447", "--connect", "tcp/robot-1:7447", "--connect", "tcp/robot-2:7447", "--listen", "tcp/0.0.0.0:7447", "--namespace", "formation", "--clock", "real", "--no-gossip", "--log-file", "/results/logs/agent_3.log"]
    networks: ["formation"]
    volumes: ["./runs/compose:/results"]
    depends_on: ["orchestrator"]
  robot-4:
    image: "zenoh-formation:latest"
    command: ["agent", "--id", "4", "--connect", "tcp/orchestrator:7447", "--connect", "tcp/world:7447", "--connect", "tcp/robot-1:7447", "--connect", "tcp/robot-2:7447", "--connect", "tcp/robot-3:7447", "--listen", "tcp/0.0.0.0:7447", "--namespace", "formation", "--clock", "real", "--no-gossip", "--log-file", "/results/logs/agent_4.log"]
    networks: ["formation"]
    volumes: ["./runs/compose:/results"]
    depends_on: ["orchestrator"]
  robot-5:
    image: "zenoh-formation:latest"
    command: ["agent", "--id", "5", "--connect", "tcp/orchestrator:7447", "--connect", "tcp/world:7447", "--connect", "tcp/robot-1:7447", "--connect", "tcp/robot-2:7447", "--connect", "tcp/robot-3:7447", "--connect", "tcp/robot-4:7447", "--listen", "tcp/0.0.0.0:7447", "--namespace", "formation", "--clock", "real", "--no-gossip", "--log-file", "/results/logs/agent_5.log"]
    networks: ["formation"]
    volumes: ["./runs/compose:/results"]
    depends_on: ["orchestrator"]
  panel:
    image: "zenoh-formation:latest"
    entrypoint: ["formation", "panel", "--connect", "tcp/orchestrator:7447", "--namespace", "formation", "--no-gossip"]
    networks: ["formation"]
    volumes: []
    depends_on: ["orchestrator"]
    profiles: ["panel"]
    stdin_open: true
    tty: true
networks:
  formation: {}
