"""Image restoration before the policy sees an observation: a camera found blurred is deblurred
(:mod:`.deblur`), one found turned is warped back (:mod:`.view`). Acts on pixels only, never on the
policy's activations (those corrections live in :mod:`vlashield.correction`)."""
