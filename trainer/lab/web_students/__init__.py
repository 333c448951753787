"""Students of the web host: MiniConv pointing students distilled from the DOM teacher
(``pointing_distill``, ``pointing_student``) and the form's routed units
(``form_units``).
"""
