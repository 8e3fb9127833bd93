description: "Study exp. 6, slowed: 5x2 line, decay 0.9977, 5000 episodes of 30 min"
line:
  steps: 5
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_F]}
    - {area: [Station_E, Conveyor_Out]}
env:
  episode_minutes: 30
agent:
  epsilon_decay: 0.9977
training:
  episodes: 5000
