# docker compose -f docker/compose.yaml up
services:
  relief:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["relief", "serve", "--host", "0.0.0.0", "--port", "8470", "--data", "/var/lib/relief", "--profile", "${RELIEF_PROFILE:-ring24-simulated}"]
    environment:
      RELIEF_API_TOKEN: ${RELIEF_API_TOKEN:?set RELIEF_API_TOKEN}
    ports:
      - "127.0.0.1:8470:8470"
    volumes:
      - relief-data:/var/lib/relief
    # real stations: pass the LED controller and the scanner through
    # devices:
    #   - /dev/ttyUSB0:/dev/ttyUSB0
    #   - /dev/bus/usb:/dev/bus/usb
    restart: unless-stopped
volumes:
  relief-data:
