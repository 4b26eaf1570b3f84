"""The TD3 trainer that produces the monitored policies (installed as ``torchrl_ood.trainers``)."""
