# The paper's protocol (Wang et al., sec. III-A): bending within +-60 deg in several directions,
# five motion cycles, about 880 frames at 30 fps.
#
# Each cycle sweeps one bending plane: straight -> +60 deg -> -60 deg -> straight, so every frame
# of bending and of unbending is seen (hysteresis). The plane turns 36 deg per cycle, so the five
# cycles visit ten bending directions 36 deg apart. Duration: 0.8 + 5 * (240/50 + 0.9) = 29.3 s
# (879 frames at 30 fps).
name: cycles
description: five bending-plane sweeps of +-60 deg, planes 36 deg apart
rate_hz: 50                  # tendon targets streamed to the controller per second
start_dwell_s: 0.8           # straight, before the first cycle
repeat: 5
rotate_deg_per_repeat: 36
limits:
  max_bend_deg: 60
  max_q_m: 0.010
  max_speed_m_s: 0.020
steps:
  - {bend_deg: 60, direction_deg: 0, speed_deg_s: 50, dwell_s: 0.3}
  - {bend_deg: -60, direction_deg: 0, speed_deg_s: 50, dwell_s: 0.3}
  - {bend_deg: 0, direction_deg: 0, speed_deg_s: 50, dwell_s: 0.3}
