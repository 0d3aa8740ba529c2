"""The visual positioning service (`supergf serve`), above the run layer: an HTTP API over
`supergf.Localizer` (`app`), its worker pool with a bounded queue (`pool`), the per-camera
sequences (`sessions`), the map's summary (`mapview`) and the web page (`page`)."""
