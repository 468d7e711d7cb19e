T_max: 32
base: mmtrans
dropout: 0.0
ff_dim: 256
future_steps: 30
head_dim: 128
hidden_dim: 128
history_steps: 20
lane_point_dim: 5
lr: 0.001
motion_dim: 4
num_heads: 2
num_lane_layers: 2
num_modes: 6
num_motion_layers: 2
num_social_layers: 2
num_subgraph_layers: 2
position_dim: 64
regions:
- - 11.477952003479004
  - -8.294201850891113
- - 37.31326675415039
  - -0.43562328815460205
- - 17.707942962646484
  - -8.138758659362793
- - 16.99966049194336
  - 8.50863265991211
- - 22.464767456054688
  - -0.4598834812641144
- - 29.895275115966797
  - -0.0166273582726717
subgraph_width: 32
summary_dim: 128
weight_decay: 0.0001
