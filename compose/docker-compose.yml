# The same services as `flipper up`, as containers (one image, see Dockerfile). The file
# describes the simulated deployment; on the robot, replace sim with the real drivers
# (servo_driver backend dynamixel, tracker_bridge source natnet) once they exist.
# Build and start from the project root: docker compose -f compose/docker-compose.yml up
x-service: &service
  image: flipper-planning:latest
  restart: on-failure
  environment:
    FLIPPER_CONFIG: /opt/flipper/compose/hosts.toml
  depends_on: [router]

services:
  router:
    build: {context: .., dockerfile: compose/Dockerfile}
    image: flipper-planning:latest
    command: ["flipper-router"]
    ports: ["7447:7447"]
    environment:
      FLIPPER_CONFIG: /opt/flipper/compose/hosts.toml
  sim:
    <<: *service
    command: ["flipper-sim"]
  mapper:
    <<: *service
    command: ["flipper-mapper"]
  planner:
    <<: *service
    command: ["flipper-planner"]
  tracker_bridge:
    <<: *service
    command: ["flipper-tracker-bridge"]
  servo_driver:
    <<: *service
    command: ["flipper-servo-driver"]
  follower:
    <<: *service
    command: ["flipper-follower"]
  recorder:
    <<: *service
    command: ["flipper-recorder", "--directory", "/var/lib/flipper/runs"]
    volumes: ["./runs:/var/lib/flipper/runs"]
