"""The structured observation language: grids, colour names, prompts, action chunks, noise.

Convert, augment, train and eval all import from here, so the text a policy is trained on is the text it
sees at evaluation time.
"""
