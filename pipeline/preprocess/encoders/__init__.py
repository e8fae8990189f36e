"""The mask and text encoders behind segment/embed: the interfaces (`base`), SAM with LangSplat's NMS (`sam`,
`nms`), OpenCLIP on mask crops (`clip`, `crops`) and the oracle backends (`oracle`)."""
