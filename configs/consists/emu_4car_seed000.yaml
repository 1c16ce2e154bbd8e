# The 4-car electric unit of seed 000 ("a 4-car electric unit, with each wheelset represented
# individually"). The seed gives no dimensions: masses, lengths, bogies and wheel radius here
# are typical values for a 4-car regional EMU (synthetic).
id: emu_4car
description: 4-car electric unit of seed 000 (dimensions synthetic)
max_speed_kmh: 120
acceleration_m_s2: 0.9
braking_m_s2: 0.9
frontal_area_m2: 10.0
cars:
  - {name: Mc1, mass_t: 48.0, length_m: 26.0, bogie_centres_m: [4.25, 21.75], bogie_wheelbase_m: 2.6, axles_per_bogie: 2, wheel_radius_m: 0.46}
  - {name: M1, mass_t: 46.0, length_m: 26.0, bogie_centres_m: [4.25, 21.75], bogie_wheelbase_m: 2.6, axles_per_bogie: 2, wheel_radius_m: 0.46}
  - {name: M2, mass_t: 46.0, length_m: 26.0, bogie_centres_m: [4.25, 21.75], bogie_wheelbase_m: 2.6, axles_per_bogie: 2, wheel_radius_m: 0.46}
  - {name: Mc2, mass_t: 48.0, length_m: 26.0, bogie_centres_m: [4.25, 21.75], bogie_wheelbase_m: 2.6, axles_per_bogie: 2, wheel_radius_m: 0.46}
