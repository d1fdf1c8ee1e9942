# A short check of every tendon: 4 s, bends towards each tendon in turn (tests, first light).
name: smoke
description: bend 30 deg towards each tendon and back
rate_hz: 50
start_dwell_s: 0.2
steps:
  - {bend_deg: 30, direction_deg: 0, speed_deg_s: 90, dwell_s: 0.1}
  - {bend_deg: 30, direction_deg: 90, speed_deg_s: 90, dwell_s: 0.1}
  - {bend_deg: 30, direction_deg: 180, speed_deg_s: 90, dwell_s: 0.1}
  - {bend_deg: 30, direction_deg: 270, speed_deg_s: 90, dwell_s: 0.1}
  - {bend_deg: 0, direction_deg: 0, speed_deg_s: 90, dwell_s: 0.2}
