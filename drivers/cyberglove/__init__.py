"""CyberGlove II / CyberTouch: binary-protocol codec, calibration and asyncio serial driver.

* :mod:`.protocol` — the wire's facts and value codecs (sans-I/O, as the next two);
* :mod:`.commands` — host → glove: the commands, and the glove side's command parser;
* :mod:`.replies` — glove → host: records and replies, and the host side's decoder
  (:class:`~.replies.GloveClient`);
* :mod:`.calibration` — per-sensor linear raw → radians, its JSON file, guided calibration;
* :mod:`.driver` — :class:`~.driver.CyberGlove` (a ``drivers.base.GloveDriver``), whose
  CyberTouch half (buzz patterns, stream pauses) is :mod:`.feedback`;
* :mod:`.probe` — :func:`~.probe.probe`; :mod:`.settings` — the ``[glove]`` configuration keys.

Nothing is re-exported here: the configuration imports :mod:`.settings`, which must not
load the asyncio driver with it.
"""
