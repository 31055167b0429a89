"""Processor of the tiny OpenVLA stand-in (remote code of the test checkpoint), written for
this project: ``processor(text, image)`` returns ``input_ids``, ``attention_mask`` and
``pixel_values`` like OpenVLA's ``PrismaticProcessor`` (tokenizer via ``AutoTokenizer``, image
processor via ``AutoImageProcessor``, both from the checkpoint directory).

The image processor resizes to ``image_size`` (a no-op for the 224 images the backend passes),
scales to [0, 1] and normalises with mean 0.5 / std 0.5 per channel.
"""
from typing import List, Union

import numpy as np
import torch
from PIL import Image
from transformers.image_processing_utils import BatchFeature, ImageProcessingMixin
from transformers.processing_utils import ProcessorMixin


class TinyImageProcessor(ImageProcessingMixin):
    model_input_names = ["pixel_values"]

    def __init__(self, image_size: int = 224, mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5), **kwargs):
        self.image_size = int(image_size)
        self.mean = list(mean)
        self.std = list(std)
        super().__init__(**kwargs)

    def _one(self, img: Image.Image) -> np.ndarray:
        img = img.convert("RGB")
        if img.size != (self.image_size, self.image_size):
            img = img.resize((self.image_size, self.image_size), Image.BICUBIC)
        x = np.asarray(img, dtype=np.float32) / 255.0
        x = (x - np.asarray(self.mean, np.float32)) / np.asarray(self.std, np.float32)
        return x.transpose(2, 0, 1)

    def __call__(self, images: Union[Image.Image, List[Image.Image]], return_tensors=None, **kwargs):
        if not isinstance(images, list):
            images = [images]
        pv = np.stack([self._one(im) for im in images])
        return BatchFeature(data={"pixel_values": pv}, tensor_type=return_tensors)


class TinyProcessor(ProcessorMixin):
    attributes = ["image_processor", "tokenizer"]
    image_processor_class = "AutoImageProcessor"
    tokenizer_class = "AutoTokenizer"

    def __init__(self, image_processor=None, tokenizer=None):
        super().__init__(image_processor, tokenizer)

    def __call__(self, text, images, return_tensors="pt", **kwargs):
        pixel_values = self.image_processor(images, return_tensors=return_tensors)["pixel_values"]
        enc = self.tokenizer(text, return_tensors=return_tensors)
        if pixel_values.shape[0] != enc["input_ids"].shape[0]:
            raise ValueError("tiny_openvla: one image per text")
        return BatchFeature(data={**enc, "pixel_values": pixel_values})
