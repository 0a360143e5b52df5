"""Everything private to one agent: its policy, critic and rewards, the maths of its update
(advantages, Fisher products, CG, the closed-form ADMM step, TRPO), and its process."""
