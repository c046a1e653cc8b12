"""needlenav.estimation.needles.spbn"""
