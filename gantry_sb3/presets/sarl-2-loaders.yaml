description: "Single-agent reference: one agent for both loaders of the all-stations line (study: 40,000 episodes, decay 0.99977)"
line:
  steps: 3
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_F]}
    - {area: [Station_A, Conveyor_Out]}
env:
  episode_minutes: 20
  # The study's rules (1-11) and our 13; rule 12, on by default, came with the study's
  # restricted work areas
  restrictions: {enabled: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 13]}
agent:
  defaults: study  # the study's DQN, which this preset's figures are of
  epsilon_decay: 0.99977
  duration_discount: false
training:
  episodes: 40000
  sarl: true
