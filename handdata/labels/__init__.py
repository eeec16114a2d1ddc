"""Pseudo-label stages (Hands23 detections, WildHands' released labels) written as label layers."""
