description: "Single-agent reference: 3x2 line, one loader serving every station (global view)"
line:
  steps: 3
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Conveyor_Out]}
env:
  episode_minutes: 20
agent:
  defaults: study  # the study's DQN, which this preset's figures are of
  epsilon_decay: 0.99311
  duration_discount: false
training:
  episodes: 2500
  sarl: true
