# The official zenohd image with the nsres router config baked in; used by
# compose.zenohd.yaml (a separate image name, so `docker-compose build` never retags
# eclipse/zenoh).  Not built in CI: Docker Hub is unreachable there.
ARG ZENOHD_IMAGE=eclipse/zenoh:1.10.2
FROM ${ZENOHD_IMAGE}
COPY zenohd.json5 /etc/zenohd/zenohd.json5
