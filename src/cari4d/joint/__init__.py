"""The contact-aware joint optimisation: contacts (`contacts`), loss terms (`losses`) and the
optimisation that sums them (`optimization`). docs/joint_optimization.md, docs/method.md.
"""
