"""ENV-CRAFT (thesis chapter 6): families of validated environments behind one fixed interface.

Candidates come from generators (procedural families, or code written by a chat model), pass a
validation pipeline run in sandboxed subprocesses, are screened by privileged agents whose
rollouts seed a pixel DQN's replay, and feed the diversity-generalisation study. docs/craft.md
is the user's contract; `trainer.lab.craft.interface` holds what every environment must meet.
"""
