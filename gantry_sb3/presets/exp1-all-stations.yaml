description: "Study exp. 1: 3x2 line, two agents, both reach every work station; 2500 episodes of 20 min"
line:
  steps: 3
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_F]}
    - {area: [Station_A, Conveyor_Out]}
env:
  episode_minutes: 20
agent:
  epsilon_decay: 0.99311
training:
  episodes: 2500
