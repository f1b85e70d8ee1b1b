//! Remote operation over MQTT: command decoding (sans-IO) and the async broker link.
