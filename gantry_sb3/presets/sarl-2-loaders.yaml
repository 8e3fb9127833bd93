description: "Single-agent reference: one agent for both loaders of the all-stations line (study: 40,000 episodes, decay 0.99977)"
line:
  steps: 3
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_F]}
    - {area: [Station_A, Conveyor_Out]}
env:
  episode_minutes: 20
agent:
  epsilon_decay: 0.99977
  duration_discount: false
training:
  episodes: 40000
  sarl: true
