"""The wireless uplink emulator: holds each frame T_up and stamps the channel into it."""
