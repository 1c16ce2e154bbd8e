# Metro de Medellín 3-car unit (coaches A, R, B), after the thesis (seed 001, §5.4):
# masses 49.9 / 44.0 / 49.0 t, car body 22.8 m, Bo-Bo bogies with an H frame, 80 km/h.
# Synthetic (not in the thesis): bogie centres, wheelbase, wheel radius, acceleration and
# braking limits, frontal area — typical values for a metro car of this size.
id: metro_3car
description: Metro de Medellín 3-car unit A-R-B (thesis seed 001); bogie details synthetic
max_speed_kmh: 80
acceleration_m_s2: 1.0
braking_m_s2: 1.0
frontal_area_m2: 10.5
cars:
  - {name: A, mass_t: 49.9, length_m: 22.8, bogie_centres_m: [3.6, 19.2], bogie_wheelbase_m: 2.5, axles_per_bogie: 2, wheel_radius_m: 0.43}
  - {name: R, mass_t: 44.0, length_m: 22.8, bogie_centres_m: [3.6, 19.2], bogie_wheelbase_m: 2.5, axles_per_bogie: 2, wheel_radius_m: 0.43}
  - {name: B, mass_t: 49.0, length_m: 22.8, bogie_centres_m: [3.6, 19.2], bogie_wheelbase_m: 2.5, axles_per_bogie: 2, wheel_radius_m: 0.43}
