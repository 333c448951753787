"""Learning from privileged state: a state teacher distilled into a pixel student
(``state_distill``), PPO with a state critic (``privileged_critic``), the teachers
(``linear_teacher``, ``grid_teacher``) and the task state recipes (``task_states``).
"""
