name: plain_ddpg
builder: plain_ddpg:build  # package.module:function
gamma: 0.99
lr: 3.0e-4
replay_size: 100000
batch_size: 128
