description: "exp2-restricted with accelerating drives: 1 m/s, 2 m/s^2 both ways, stations where the segment times put them at 1 m/s (a drive costs 0.5 s more, each stop on the way another 0.5 s)"
line:
  steps: 3
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_D]}
    - {area: [Station_C, Conveyor_Out]}
  kinematics: {max_speed: 1.0, acceleration: 2.0, deceleration: 2.0}
env:
  episode_minutes: 20
  restrictions: {enabled: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]}
agent:
  defaults: study  # the study's DQN, which this preset's figures are of
