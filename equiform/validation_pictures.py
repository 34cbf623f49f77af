"""Stored class path, kept: configs written before the layout of ``docs/architecture.md`` name
``equiform.validation_pictures.ValidationPictures``; the callback lives in
:mod:`equiform.training.validation_pictures`."""

from equiform.training.validation_pictures import ValidationPictures

__all__ = ["ValidationPictures"]
